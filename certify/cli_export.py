"""``certify export CERT --lang c|python``: the handler (a thin shell over
:func:`certify.export.exporter.export_controller`).

The certificate is read and verified as ``certify verify`` does (same file rules, same keys:
``--key`` PEM or JWKS, else the configured key); ``--spec`` must be the certificate's spec (exit
2 otherwise) and supplies the data where the certificate holds only their digest. The files go
to ``--out`` (default ``controller/``); stdout says what was written (``--json``: what was
embedded and the paths).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from certify.cli_commands import _read_certificate, _verification_keys
from certify.cli_output import EXIT_OK, Console, dump_json

#: Where the files go without ``--out``.
DEFAULT_OUT = "controller"


def cmd_export(args: argparse.Namespace, console: Console) -> int:
    from certify.export.exporter import export_controller
    from certify.statement.spec import load_spec_file

    raw = _read_certificate(args.cert)
    keys = _verification_keys(args.key)
    spec = load_spec_file(args.spec) if args.spec else None
    result = export_controller(raw, keys, args.lang, spec=spec)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, text in result.files.items():
        path = out / name
        path.write_text(text, encoding="utf-8")
        paths.append(str(path))
    doc = {k: v for k, v in result.to_json().items() if k != "files"}
    if args.json:
        print(dump_json({**doc, "files": paths}))
    else:
        law = result.law
        print(f"statement sha256:{doc['statement_sha256']} (keyid {doc['keyid']})")
        print(
            f"controller  n = {law.n}, m = {law.m}, N = {law.N} points; "
            f"{law.flops_per_call} flops a call, {law.embedded_doubles * 8} bytes of data"
        )
        for p in paths:
            console.info(f"wrote {p}")
    return EXIT_OK
