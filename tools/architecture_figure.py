"""docs/figures/architecture.png: the layers and the imports between packages, as they are.

    python tools/architecture_figure.py [--out docs/figures/architecture.png]

Drawn from the layer table and the import graph that tests/test_architecture.py checks, so
the picture cannot drift from the code: one box per package (its modules' lines of code in
it), one arrow per package-to-package import, lowest layer at the bottom.
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import FancyBboxPatch

ROOT = Path(__file__).resolve().parents[1]
LAYER_NAMES = ("foundations", "pure computation", "interfaces and checks",
               "backends | offline simulation", "runtime", "apps")


def _architecture_test():
    spec = importlib.util.spec_from_file_location(
        "test_architecture", ROOT / "tests" / "test_architecture.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(ROOT / "docs" / "figures" / "architecture.png"))
    args = p.parse_args()
    arch = _architecture_test()
    graph = arch._graph()
    files = arch._module_files()
    lines: dict[str, int] = {}
    for module, path in files.items():
        comp = arch._component(module)
        lines[comp] = lines.get(comp, 0) + len(path.read_text().splitlines())
    edges = {(arch._component(m), arch._component(t)) for m, ts in graph.items() for t in ts}
    # The apps import from every layer: their arrows would hide the others'.
    edges = {(a, b) for a, b in edges
             if a != b and "ehs_rt" not in (a, b) and a != "ehs_rt.apps"}

    fig, ax = plt.subplots(figsize=(11, 7.5))
    box_h = 0.55
    centre: dict[str, tuple[float, float]] = {}
    for row, layer in enumerate(arch.LAYERS):
        comps = [c for c in layer if c != "ehs_rt"]
        step = min(2.3, 10.5 / len(comps))
        box_w = step - 0.3
        y = row * 1.25
        ax.text(-0.6, y, f"{row}  {LAYER_NAMES[row]}", ha="right", va="center", fontsize=9,
                color="0.35")
        for j, comp in enumerate(comps):
            x = (j - (len(comps) - 1) / 2) * step + 5.0
            centre[comp] = (x, y)
            ax.add_patch(FancyBboxPatch((x - box_w / 2, y - box_h / 2), box_w, box_h,
                                        boxstyle="round,pad=0.03", fc=f"C{row}", alpha=0.25,
                                        ec=f"C{row}"))
            ax.text(x, y + 0.07, comp.removeprefix("ehs_rt."), ha="center", va="center",
                    fontsize=10, weight="bold")
            ax.text(x, y - 0.15, f"{lines.get(comp, 0)} lines", ha="center", va="center",
                    fontsize=7, color="0.3")
    for a, b in sorted(edges):
        (xa, ya), (xb, yb) = centre[a], centre[b]
        same_row = abs(ya - yb) < 1e-9
        ax.annotate("", xy=(xb, yb + (0 if same_row else box_h / 2)),
                    xytext=(xa, ya - (0 if same_row else box_h / 2)),
                    arrowprops={"arrowstyle": "->", "color": "0.45", "lw": 0.7,
                                "shrinkA": 2, "shrinkB": 2,
                                "connectionstyle": "arc3,rad=0.25" if same_row else "arc3"})
    ax.set_xlim(-4.2, 10.6)
    ax.set_ylim(-0.8, (len(arch.LAYERS) - 1) * 1.25 + 0.8)
    ax.axis("off")
    ax.set_title("ehs-rt: packages by layer; arrows are imports, only downwards or sideways "
                 "(the apps, which import from every layer, without theirs)", fontsize=10)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    print(f"wrote {out} ({len(centre)} packages, {len(edges)} package imports)")


if __name__ == "__main__":
    main()
