"""The host path: one small stiff problem on the CPU, its bookkeeping in Python floats and NumPy.

A single row of a few components makes every torch op of the batched loop (``adaptive.py``) cost
microseconds of dispatch for a few flops: radau5 spent 5x its field's time in them. Here the
same algorithm runs on one row with Python floats for the step control and NumPy (LAPACK on
``D x D``) for the Newton iterations, while ``func`` and its Jacobians stay in torch. It takes
the batched loop's steps: the same tests in the same order, and elementwise arithmetic in the
same dtype (only reductions and LU may round in another order). ``serves(setup, config)`` says
when it applies.
"""
