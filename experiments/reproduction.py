"""The table of the paper's claims, from the committed results (dass_mjx.reproduction).

    python -m experiments.reproduction            # docs/reproduction.json and .md, README's block
    python -m experiments.reproduction --check    # exit 1 where the committed table differs

Reads only committed JSON files: run it after a result under docs/ changes.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from dass_mjx import reproduction


@dataclasses.dataclass
class Args:
    out: Path = Path("docs/reproduction.json")  # the .md is written beside it
    check: bool = False  # compare the committed table with its sources instead of writing
    readme: Path | None = Path("README.md")  # its claims block is rewritten (None: leave it)


def main(args: Args) -> int:
    if args.check:
        problems = reproduction.check_table(json.loads(args.out.read_text()))
        print("\n".join(problems) or f"{args.out}: every claim agrees with its sources")
        return 1 if problems else 0
    from dass_mjx import provenance

    table = reproduction.build()
    provenance.write_text_atomic(args.out, json.dumps(table, indent=1) + "\n")
    provenance.write_text_atomic(args.out.with_suffix(".md"), reproduction.markdown(table) + "\n")
    if args.readme is not None:
        provenance.write_text_atomic(
            args.readme, reproduction.with_readme_block(args.readme.read_text(), table)
        )
    held = sum(r["holds"] is True for r in table["claims"])
    print(f"wrote {args.out} and {args.out.with_suffix('.md')}: {held} of {len(table['claims'])} claims hold")
    return 0


if __name__ == "__main__":
    from experiments import parse_cli

    raise SystemExit(main(parse_cli(Args)))
