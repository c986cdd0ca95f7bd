"""Implicit methods for stiff problems: the stage solve (Newton in ``newton``, with Jacobians from
``jacobian`` and GMRES in ``krylov``), the fixed-step loop (``fixed``) and the adaptive one
(``adaptive``), and the methods on them: radau5 (``radau``, ``radau_algebra``, ``radau_fused``), kvaerno5/3
(``esdirk``), with their tableaux. ``host/`` runs the adaptive loop for one small row on Python floats and NumPy."""
