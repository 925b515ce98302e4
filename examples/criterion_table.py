"""The table "The parts of one event" of docs/performance.md from the output of `cargo bench`.

    cargo bench -p asm-core 2>&1 | tee docs/criterion.txt
    python examples/criterion_table.py docs/criterion.txt

Prints one Markdown row per benchmark with the median (criterion's middle estimate) of each
recorded state, in the order of the docs' columns (states it does not know last, by name).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

STATES = [
    ("2d_n256_p100_seed1", "2D N=256"),
    ("2d_n512_p100_seed1", "2D N=512"),
    ("2d_n1024_p100_seed1", "B1: 2D N=1024"),
    ("2d_n1024_p1000_seed1", "2D N=1024 p=1000"),
    ("3d_n256_p100_seed1", "3D N=256 p=100"),
    ("3d_n256_p1000_seed1", "3D N=256 p=1000"),
    ("3d_n2000_p100_seed1", "3D N=2000 p=100"),
    ("3d_n2000_p1000_seed8_near_jamming", "3D N=2000 p=1000"),
    ("3d_n2048_p1000_tiled", "B2: 3D N=2048 p=1000 (tiled)"),
]
ROWS = [
    ("contact_detection_cells", "contact detection, cell list"),
    ("contact_detection_parry_bvh", "contact detection, parry BVH"),
    ("assembly", "pattern and assembly of N"),
    ("symbolic_and_numeric_factorisation", "symbolic + numeric factorisation"),
    ("numeric_factorisation", "numeric factorisation"),
    ("solve_pair", "one solve pair (the floor)"),
    ("product_with_N", "product with N"),
    ("lcp_from_scratch", "LCP from scratch (from_state)"),
    ("one_collision_refactor", "one collision, `refactor`"),
    ("one_collision_reuse", "one collision, `reuse`"),
    ("one_collision_pcg", "one collision, `pcg`"),
]
TIME = re.compile(r"^(\S+)/(\S+)\s*\n\s+time:\s+\[\S+ \S+ (\S+) (\S+) \S+ \S+\]", re.M)


def main(path: str) -> None:
    text = Path(path).read_text()
    medians = {(s, b): f"{float(v):.3g} {u}" for s, b, v, u in TIME.findall(text)}
    # the states of the docs' columns that the run has, then any other it has, by name
    found = {s for s, _ in medians}
    states = [(s, label) for s, label in STATES if s in found]
    states += [(s, s) for s in sorted(found - {s for s, _ in STATES})]
    print("| | " + " | ".join(label for _, label in states) + " |")
    print("|---|" + "---:|" * len(states))
    for bench, label in ROWS:
        cells = [medians.get((s, bench), "–") for s, _ in states]
        print(f"| {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs/criterion.txt")
