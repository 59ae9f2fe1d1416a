"""The region-of-attraction sweeps of docs/proof.md, read back from a sweep's table.

``python -m quadcosim.cosim.roa results/sweeps/roa-tilt`` writes ``roa.md`` (the table:
per grid point whether the loop recovered, how long it took and which checks failed) and
``roa.png`` into that folder: for a sweep over two axes a map of the settle time, for one
axis the settle time against it and, for a sweep over the offset distance, the line that
an approach at g M4 predicts (slope 1 / (g M4)). matplotlib is imported only to draw.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

import numpy as np

#: Checks that mean the loop did not recover (the others are the proof's bounds).
RECOVERY = ("completes", "settle time", "min z")


def read_table(folder: str | Path) -> tuple[list[str], list[dict]]:
    """The axes (the columns between ``key`` and ``status``) and the rows of runs.csv."""
    with open(Path(folder) / "runs.csv", newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        cols = reader.fieldnames or []
    axes = cols[cols.index("key") + 1:cols.index("status")]
    return axes, rows


def _num(v: str) -> float:
    return float(v) if v not in ("", "None", "nan") else math.nan


def classify(row: dict) -> dict:
    """recovered (completed, settled, never touched the ground), its settle time, and the
    failed checks split into recovery and proof-bound failures."""
    failed = [c for c in row["checks_failed"].split("; ") if c]
    rec = [c for c in failed if c.startswith(RECOVERY)]
    bounds = [c for c in failed if c.startswith(("T1", "T2", "T3", "|"))]
    ok = row["status"] == "completed" and not rec
    return {"recovered": ok, "settle_time": _num(row["settle_time"]) if ok else math.nan,
            "failed": rec, "bounds_failed": bounds}


def approach_slope(distance, settle) -> tuple[float, float]:
    """Least-squares slope and intercept of settle time against distance."""
    d, s = np.asarray(distance, float), np.asarray(settle, float)
    ok = np.isfinite(s)
    A = np.column_stack([d[ok], np.ones(ok.sum())])
    (k, c), *_ = np.linalg.lstsq(A, s[ok], rcond=None)
    return float(k), float(c)


def table_md(axes: list[str], rows: list[dict]) -> str:
    head = [*axes, "recovered", "settle time [s]", "proof bounds", "what failed"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        c = classify(r)
        st = "" if math.isnan(c["settle_time"]) else f"{c['settle_time']:.1f}"
        lines.append("| " + " | ".join(
            [*(f"{float(r[a]):g}" for a in axes), "yes" if c["recovered"] else "no", st,
             "held" if not c["bounds_failed"] else "; ".join(c["bounds_failed"]),
             "; ".join(c["failed"])]) + " |")
    return "\n".join(lines) + "\n"


def draw(axes: list[str], rows: list[dict], path: Path, M4: float = 0.1,
         g: float = 9.81) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cls = [classify(r) for r in rows]
    fig, ax = plt.subplots(figsize=(7, 5), dpi=110)
    if len(axes) == 2:
        xs = sorted({float(r[axes[0]]) for r in rows})
        ys = sorted({float(r[axes[1]]) for r in rows})
        Z = np.full((len(ys), len(xs)), np.nan)
        for r, c in zip(rows, cls, strict=True):
            Z[ys.index(float(r[axes[1]])), xs.index(float(r[axes[0]]))] = c["settle_time"]
        im = ax.pcolormesh(_edges(xs), _edges(ys), np.ma.masked_invalid(Z), cmap="viridis",
                           shading="flat")
        fig.colorbar(im, ax=ax, label="settle time [s]")
        for r, c in zip(rows, cls, strict=True):
            x, y = float(r[axes[0]]), float(r[axes[1]])
            if c["recovered"]:
                text = f"{c['settle_time']:.0f}"
            else:  # g: touched the ground; >: not back by the end of the run
                text = "g" if any(f.startswith("min z") for f in c["failed"]) else ">"
            if c["recovered"] and c["bounds_failed"]:
                text += "*"
            ax.text(x, y, text, ha="center", va="center", fontsize=8,
                    color="white" if c["recovered"] else "red")
        ax.set_xlabel(axes[0])
        ax.set_ylabel(axes[1])
        ax.set_title("time to recover [s] (g: touched the ground; >: not back by the "
                     "end;\n*: a bound on T1..T3 failed)", fontsize=10)
    else:
        x = np.array([float(r[axes[0]]) for r in rows])
        s = np.array([c["settle_time"] for c in cls])
        ax.plot(x, s, "o-", label="settle time (plant)")
        k, c0 = approach_slope(x[x >= 4], s[x >= 4])
        xx = np.linspace(0, x.max(), 50)
        ax.plot(xx, c0 + xx / (g * M4), "r:",
                label=f"slope 1/(g M4) = {1 / (g * M4):.3f} s/m (fit: {k:.3f} s/m)")
        ax.set_xlabel(axes[0] + " [m]")
        ax.set_ylabel("settle time [s]")
        ax.legend()
        ax.set_title("time to recover against the offset")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _edges(v: list[float]) -> np.ndarray:
    v = np.asarray(v, float)
    mid = (v[1:] + v[:-1]) / 2
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m quadcosim.cosim.roa",
                                description="table and figure of a region-of-attraction "
                                            "sweep")
    p.add_argument("folder", help="the sweep's output folder (holds runs.csv)")
    p.add_argument("--M4", type=float, default=0.1, help="M4 of the approach line")
    a = p.parse_args(argv)
    folder = Path(a.folder)
    if not (folder / "runs.csv").is_file():
        print(f"roa: {folder}: no runs.csv (run the sweep first)", file=sys.stderr)
        return 2
    try:
        axes, rows = read_table(folder)
        if not rows or not 1 <= len(axes) <= 2:
            raise ValueError(f"{len(rows)} runs over {len(axes)} axes (1 or 2 needed)")
        classified = [classify(r) for r in rows]
        for r in rows:
            [float(r[a]) for a in axes]
    except (KeyError, ValueError, csv.Error) as e:
        print(f"roa: {folder / 'runs.csv'}: not a sweep table of one or two numeric axes "
              f"({e})", file=sys.stderr)
        return 2
    (folder / "roa.md").write_text(table_md(axes, rows))
    draw(axes, rows, folder / "roa.png", a.M4)
    if len(axes) == 1:
        x = [float(r[axes[0]]) for r in rows]
        s = [classify(r)["settle_time"] for r in rows]
        k, c0 = approach_slope([v for v in x if v >= 4], [t for v, t in zip(x, s,
                               strict=True) if v >= 4])
        print(f"settle time = {c0:.2f} s + {k:.4f} s/m x distance (from 4 m on); "
              f"1/(g M4) = {1 / (9.81 * a.M4):.4f} s/m")
    n = sum(c["recovered"] for c in classified)
    print(f"{n} of {len(rows)} recovered; wrote {folder / 'roa.md'}, {folder / 'roa.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
