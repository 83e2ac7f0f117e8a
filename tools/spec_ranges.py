"""Write (or check) README.md's table of the spec's numeric ranges, from
certify.statement.spec_ranges.

    python tools/spec_ranges.py           # after changing certify/statement/spec_ranges.py
    python tools/spec_ranges.py --check   # exit 1 if README.md is not current

The table sits between ``<!-- spec-ranges:begin -->`` and ``<!-- spec-ranges:end -->``;
``tests/test_spec_computable.py`` fails while it differs from what the data generate.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from certify.statement.spec_ranges import markdown_table

README = Path(__file__).resolve().parent.parent / "README.md"
BEGIN, END = "<!-- spec-ranges:begin -->\n", "<!-- spec-ranges:end -->"


def rendered(text: str) -> str:
    """``text`` (README.md) with the block between the markers regenerated."""
    head, found, rest = text.partition(BEGIN)
    if not found or END not in rest:
        raise SystemExit(f"{README}: the markers {BEGIN.strip()} … {END} are missing")
    _, _, tail = rest.partition(END)
    return head + BEGIN + markdown_table() + END + tail


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only compare, write nothing")
    args = parser.parse_args(argv)
    current = README.read_text(encoding="utf-8")
    text = rendered(current)
    if args.check:
        if current != text:
            print(f"{README} is stale: run python tools/spec_ranges.py", file=sys.stderr)
            return 1
        return 0
    README.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
