"""The controller and the plant: the funnel controller's synthesis, the closed-loop simulation
and the built-in systems (the paper's case study and others).

May import ``certify.base`` only: it knows nothing of the GP or of its bounds.
"""
