"""Controllers exported as code from a verified certificate (``certify export``): the law of
eq. (13) with its GP posterior and a runtime monitor, as C99 (``c_source``) or as a
standard-library Python module (``py_source``); ``law`` reads the numbers, ``exporter`` is the
one entry point. A view of a signed statement, like the report.

May import the packages from ``certify.base`` to ``certify.statement``; never the pipeline,
the report, the SDK or the CLI.
"""
