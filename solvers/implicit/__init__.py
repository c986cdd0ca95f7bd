"""Implicit methods for stiff problems: the stage solve (Newton in ``newton``, with Jacobians from
``jacobian``, GMRES in ``krylov`` and the linear solves in ``linear_solve``), the fixed-step loop
(``fixed``) and the one adaptive loop (``adaptive``, over ``row_ops``, with its controller in
``step_size``), and the methods on them: radau5 (``radau``, ``radau_algebra``, ``radau_fused``),
kvaerno5/3 (``esdirk``), with their tableaux. ``host/`` holds the NumPy stage kernels that the
adaptive loop runs for one small CPU row on ``FloatOps``."""
