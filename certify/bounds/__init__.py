"""The bounds on the model error: σ̄ and the deterministic RKHS β̃ (``rkhs``), the Monte-Carlo
sup statistics, the field law and the Kac–Rice box bound, and the statistics under them
(intervals, Gaussian tails, confidence sequences).

May import ``certify.base`` and ``certify.model``.
"""
