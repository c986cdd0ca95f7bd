"""The host path's stage kernels: one small stiff row on the CPU, its Newton iterations on NumPy.

A single row of a few components makes every torch op cost microseconds of dispatch for a few
flops: radau5 spent 5x its field's time in them. The adaptive loop (``adaptive.py``) runs such a
row on ``FloatOps`` (Python floats), and these kernels solve its stages with NumPy and LAPACK on
``D x D`` (``linear_solve.HostLU``), while ``func`` and its Jacobians stay in torch
(``host_problem.py``). ``method.host_serves(setup, config)`` says when the host path applies.
"""
