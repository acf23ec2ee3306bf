"""Regenerate the generated parts of the documentation from the code (``--check``: exit 1 if stale).

docs/configuration.md holds two blocks between ``<!-- generated: NAME ... -->`` and ``<!-- end generated -->``:
``presets`` and ``keys``, written by ``lsw config presets --markdown`` / ``lsw config keys --markdown``
(lsw.cli.config: the same functions ``lsw config`` prints with). tests/test_docs.py checks they are current.

    python scripts/gen_docs.py           # rewrite the blocks in place
    python scripts/gen_docs.py --check   # exit 1, naming the stale page, when a block differs
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PAGE = REPO / "docs" / "configuration.md"
_BLOCK = re.compile(r"(<!-- generated: (\w+)[^>]*-->\n)(.*?)(<!-- end generated -->)", re.S)


def generators() -> dict:
    from lsw.cli.config import keys_markdown, presets_markdown
    return {"presets": presets_markdown, "keys": keys_markdown}


def render(text: str) -> str:
    """``text`` with every generated block replaced by its generator's current output."""
    gens = generators()

    def fill(m):
        if m.group(2) not in gens:
            raise ValueError(f"{PAGE}: unknown generated block {m.group(2)!r} (known: {', '.join(gens)})")
        return m.group(1) + "\n" + gens[m.group(2)]() + "\n" + m.group(4)

    return _BLOCK.sub(fill, text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="do not write; exit 1 when a page is stale")
    args = ap.parse_args(argv)
    text = PAGE.read_text(encoding="utf-8")
    new = render(text)
    if args.check:
        if new != text:
            print(f"{PAGE.relative_to(REPO)} is stale: run python scripts/gen_docs.py", file=sys.stderr)
            return 1
        return 0
    if new != text:
        PAGE.write_text(new, encoding="utf-8")
        print(f"wrote {PAGE.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    sys.exit(main())
