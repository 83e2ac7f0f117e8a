"""The model: the GP fit and posterior (``gp``), its subsets of data rows, the estimation of ẋ
from logged trajectories (``derivatives``) and the evaluation grid over the box.

May import ``certify.base`` only.
"""
