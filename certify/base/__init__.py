"""Foundations: named errors, array shapes, strict JSON and bounded user files, canonical JSON,
deadlines and cancellation, run statistics and the description of the numerical stack.

Imports only the standard library, third-party packages and other modules of ``certify.base``.
"""
