"""Implicit methods for stiff problems: the stage solve (Newton in ``newton``, with Jacobians from
``jacobian`` and GMRES in ``krylov``), the fixed-step loop (``fixed``) and the adaptive one
(``adaptive``), and the methods on them: radau5 (``radau``), kvaerno5/3 (``esdirk``), with their tableaux."""
