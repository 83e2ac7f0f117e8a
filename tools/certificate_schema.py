"""Write (or check) the published JSON Schema of a certificate, docs/certificate.schema.json.

    python tools/certificate_schema.py           # after changing certify/statement/schema.py
    python tools/certificate_schema.py --check   # exit 1 if the file is not current

``tests/test_certificate.py`` fails while the file differs from what
:func:`certify.statement.schema.json_schema` generates.
"""

from __future__ import annotations

import argparse
import sys

from certify.statement.certificate import SCHEMA_PATH, json_schema_text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only compare, write nothing")
    args = parser.parse_args(argv)
    text = json_schema_text()
    if args.check:
        current = SCHEMA_PATH.read_text(encoding="utf-8") if SCHEMA_PATH.exists() else ""
        if current != text:
            print(
                f"{SCHEMA_PATH} is stale: run python tools/certificate_schema.py", file=sys.stderr
            )
            return 1
        return 0
    SCHEMA_PATH.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
