"""The HTML report, a view of a signed certificate (``render``): its sections, fields and
figures, the plots, the safe-HTML builder and the stylesheet (``report.css``).

May import the packages from ``certify.base`` to ``certify.statement``; never the pipeline,
the SDK or the CLI.
"""
