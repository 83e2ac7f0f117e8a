"""The SDK: the REST client of the service, async (``_client_async``) and sync (generated from
it by ``tools/unasync.py``), the public names (``client``) and their shared ``core``.

May import the packages from ``certify.base`` to ``certify.statement``; never the report.
"""
