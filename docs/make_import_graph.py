"""Draw the tree's import graph by layer: docs/figures/import_graph.png.

``python3 docs/make_import_graph.py`` from a clone (needs grimp, which
import-linter brings: ``pip install -e '.[test]'``). Boxes are the packages and
the system layer's parts, arrows the imports between them (with how many module
edges each carries), rows the layers of pyproject.toml's import-linter contract.
"""

from __future__ import annotations

import collections
import sys
from pathlib import Path

import grimp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: (box, layer row from the top); a module belongs to the longest box name it starts with
BOXES = {
    "ionspark.cli": 0,
    "ionspark.api": 1,
    "ionspark.lab": 2, "ionspark.studies": 2, "ionspark.results": 2,
    "ionspark (scenario, test cell, recorder)": 2,
    "plant": 3, "ecu": 3, "pc_host": 3,
    "dbc": 4,
}
CELL = ("ionspark.scenario", "ionspark.testcell", "ionspark.recorder", "ionspark.recording",
        "ionspark.jsonable")
LAYER_NAMES = ("command line", "Python API", "system", "nodes", "CAN contract")


def box_of(module: str) -> str | None:
    if module.startswith(CELL):
        return "ionspark (scenario, test cell, recorder)"
    best = [b for b in BOXES if module == b or module.startswith(b + ".")]
    return max(best, key=len) if best else None


def edges() -> collections.Counter:
    sys.path.insert(0, str(ROOT))
    graph = grimp.build_graph("dbc", "plant", "ecu", "pc_host", "ionspark")
    count: collections.Counter = collections.Counter()
    for module in graph.modules:
        for imported in graph.find_modules_directly_imported_by(module):
            a, b = box_of(module), box_of(imported)
            if a and b and a != b:
                count[(a, b)] += 1
    return count


def main(path: Path = ROOT / "docs" / "figures" / "import_graph.png") -> Path:
    count = edges()
    rows = collections.defaultdict(list)
    for box, row in BOXES.items():
        rows[row].append(box)
    pos = {}
    for row, boxes in rows.items():
        for i, box in enumerate(boxes):
            pos[box] = ((i + 0.5) / len(boxes), 1.0 - row / (len(rows) - 0.5))
    fig, ax = plt.subplots(figsize=(12, 7.5))
    for (a, b), n in count.items():
        (x0, y0), (x1, y1) = pos[a], pos[b]
        ax.annotate("", xy=(x1, y1 + 0.05), xytext=(x0, y0 - 0.05),
                    arrowprops={"arrowstyle": "->", "color": "0.45",
                                "lw": 0.6 + 0.25 * n ** 0.5, "shrinkA": 4, "shrinkB": 4,
                                "connectionstyle": "arc3,rad=0.08"})
        ax.text(0.5 * (x0 + x1) + 0.01, 0.5 * (y0 + y1), str(n), fontsize=7, color="0.3")
    colours = ("#f4d03f", "#f9e79f", "#aed6f1", "#abebc6", "#f5b7b1")
    for box, (x, y) in pos.items():
        ax.text(x, y, box.replace("ionspark (", "ionspark\n("), ha="center", va="center",
                fontsize=9, bbox={"boxstyle": "round,pad=0.5", "fc": colours[BOXES[box]],
                                  "ec": "0.3"})
    for row, name in enumerate(LAYER_NAMES):
        ax.text(-0.02, 1.0 - row / (len(rows) - 0.5), name, ha="right", va="center",
                fontsize=10, style="italic")
    ax.set_xlim(-0.2, 1.02)
    ax.set_ylim(-0.12, 1.1)
    ax.axis("off")
    ax.set_title("ionspark's imports, by layer (arrow: imports; number: module edges). "
                 "Between layers arrows only point down; none joins plant, ecu and pc_host.",
                 fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return path


if __name__ == "__main__":
    print(main())
