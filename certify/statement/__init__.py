"""What is certified and how it is written down: the spec and its computable ranges, the
sequential sampling plan the spec asks for, the certificate statement and its schema, DSSE
signing and the keys.

May import ``certify.base``, ``certify.model``, ``certify.bounds.rkhs`` and ``certify.control``.
"""
