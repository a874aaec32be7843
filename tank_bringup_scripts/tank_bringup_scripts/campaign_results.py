"""A campaign's results on disk: finished batches, ``runs.parquet``, ``summary.md`` and figures.

``DIR/campaign.json`` holds the campaign's digest and size; each finished batch is one file
``DIR/parts/part-<first run>.parquet``, written to a temporary name and renamed, so a killed
campaign leaves only whole batches and ``--resume`` runs exactly the runs no part holds.
``runs.parquet`` is every part's rows in run order, written once every run is done, and
``timing.json`` the throughput of the last (or resumed) execution.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

STATE = "campaign.json"
PARTS = "parts"
RUNS = "runs.parquet"
SUMMARY = "summary.md"
TIMING = "timing.json"

#: summary.md's metrics: column, label, format.
SUMMARY_METRICS = (
    ("iae_m_s", "IAE [m s]", "{:.3f}"),
    ("ise_m2_s", "ISE [m² s]", "{:.3f}"),
    ("undershoot_m", "largest undershoot [m]", "{:.4f}"),
    ("lowest_level_m", "lowest level [m]", "{:.4f}"),
    ("input_movement_m3s", "input movement Σ|Δq| [m³/s]", "{:.4f}"),
    ("violations", "constraint violations [samples]", "{:.0f}"),
    ("fallbacks", "solver fallbacks [samples]", "{:.0f}"),
    ("solve_p50_ms", "median solve time [ms]", "{:.3f}"),
)


class CampaignDirectory:
    """The results directory ``root`` of the campaign with ``digest`` and ``total`` runs."""

    def __init__(self, root: str | os.PathLike[str], digest: str, total: int) -> None:
        self.root, self.digest, self.total = Path(root), digest, total

    @property
    def parts(self) -> Path:
        return self.root / PARTS

    def holds_campaign(self) -> bool:
        return (self.root / STATE).exists()

    def check_resumable(self) -> None:
        """ValueError unless ``root`` holds this very campaign."""
        try:
            state = json.loads((self.root / STATE).read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"{self.root}: no campaign to resume ({exc})") from None
        if state.get("digest") != self.digest or state.get("total") != self.total:
            raise ValueError(f"{self.root} holds another campaign (digest {state.get('digest')}, "
                             f"{state.get('total')} runs; this one: {self.digest}, {self.total} runs)")

    def create(self, spec_text: str) -> None:
        self.parts.mkdir(parents=True, exist_ok=True)
        (self.root / "campaign.yaml").write_text(spec_text)
        (self.root / STATE).write_text(json.dumps({"digest": self.digest, "total": self.total}) + "\n")

    def done(self) -> set[int]:
        """The indices of the runs whose rows are on disk."""
        done: set[int] = set()
        for path in sorted(self.parts.glob("part-*.parquet")):
            done.update(pq.read_table(path, columns=["run"]).column("run").to_pylist())
        return done

    def write_part(self, rows: list[dict[str, Any]]) -> None:
        """One finished batch, atomically."""
        table = pa.Table.from_pylist(rows)
        final = self.parts / f"part-{rows[0]['run']:07d}.parquet"
        temporary = self.parts / f".{final.name}.{os.getpid()}.tmp"
        pq.write_table(table, temporary)
        os.replace(temporary, final)

    def assemble(self) -> pa.Table:
        """Every part's rows in run order, written to ``runs.parquet``; ValueError if a run is
        missing or present twice."""
        tables = [pq.read_table(path) for path in sorted(self.parts.glob("part-*.parquet"))]
        table = pa.concat_tables(tables, promote_options="default").sort_by("run")
        runs = table.column("run").to_pylist()
        if runs != list(range(self.total)):
            missing = sorted(set(range(self.total)) - set(runs))
            raise ValueError(f"{self.root}: {len(runs)} rows for {self.total} runs "
                             f"(missing {missing[:10]}, {len(runs) - len(set(runs))} repeated)")
        pq.write_table(table, self.root / RUNS)
        return table


def _groups(rows: list[dict[str, Any]]) -> dict[tuple, list[dict[str, Any]]]:
    """Rows by (scenario, mode, grid point)."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for row in rows:
        point = tuple((k[len("setting_"):], row[k]) for k in sorted(row) if k.startswith("setting_"))
        groups.setdefault((row["scenario"], row["mode"], point), []).append(row)
    return groups


def summary_markdown(rows: list[dict[str, Any]], title: str) -> str:
    """Per scenario, mode (and grid point): median and 5 / 95 % percentiles of each metric,
    the failure rate (runs that broke a constraint) and the rate of runs with a fallback."""
    lines = [f"# {title}", "", f"{len(rows)} runs. Each cell: median [5 %, 95 %].", ""]
    groups = _groups(rows)
    header = ["scenario", "mode", "grid point", "runs", "failure rate", "runs with a fallback",
              *(label for _, label, _ in SUMMARY_METRICS)]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for (scenario, mode, point), group in groups.items():
        cells = [scenario, mode, ", ".join(f"{k}={v:g}" for k, v in point) or "-", str(len(group)),
                 f"{np.mean([r['violations'] > 0 for r in group]):.1%}",
                 f"{np.mean([r['fallbacks'] > 0 for r in group]):.1%}"]
        for column, _, fmt in SUMMARY_METRICS:
            values = np.array([r[column] for r in group], dtype=float)
            p5, p50, p95 = np.percentile(values, [5, 50, 95])
            cells.append(f"{fmt.format(p50)} [{fmt.format(p5)}, {fmt.format(p95)}]")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points (x, y) that no other point beats in both (smaller is better),
    sorted by x."""
    order = sorted(range(len(points)), key=lambda i: points[i])
    front, best = [], np.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def draw_figures(rows: list[dict[str, Any]], out: Path) -> list[Path]:
    """IAE distributions per mode; IAE against the k_v factor (when k_v varies); IAE against input
    movement over the grid, with the Pareto front (when the grid has more than one point)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[Path] = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        written.append(out / name)
        fig.savefig(written[-1], dpi=100)
        plt.close(fig)

    modes = sorted({r["mode"] for r in rows})
    scenarios = sorted({r["scenario"] for r in rows})
    fig, axes = plt.subplots(1, len(scenarios), figsize=(6 * len(scenarios), 4), squeeze=False)
    for ax, scenario in zip(axes[0], scenarios):
        data = [[r["iae_m_s"] for r in rows if r["mode"] == m and r["scenario"] == scenario] for m in modes]
        ax.boxplot(data, tick_labels=[m.upper() for m in modes], whis=(5, 95))
        ax.set_title(f"IAE per mode, scenario {scenario}")
        ax.set_ylabel("IAE [m s]")
    save(fig, "iae_distribution.png")
    if any("k_v_factor" in r for r in rows):
        fig, ax = plt.subplots(figsize=(7, 4))
        for mode in modes:
            sel = [r for r in rows if r["mode"] == mode]
            ax.scatter([100 * (r["k_v_factor"] - 1) for r in sel], [r["iae_m_s"] for r in sel], s=6,
                       label=mode.upper(), alpha=0.6)
        ax.set_xlabel("k_v of the plant against the model [%]")
        ax.set_ylabel("IAE [m s]")
        ax.legend()
        save(fig, "iae_vs_kv.png")
    groups = _groups(rows)
    if len({point for _, _, point in groups}) > 1:
        fig, ax = plt.subplots(figsize=(7, 4))
        for mode in modes:
            keys = [key for key in groups if key[1] == mode]
            points = [(float(np.median([r["input_movement_m3s"] for r in groups[k]])),
                       float(np.median([r["iae_m_s"] for r in groups[k]]))) for k in keys]
            line = ax.scatter(*zip(*points), label=mode.upper())
            front = pareto_front(points)
            ax.plot([points[i][0] for i in front], [points[i][1] for i in front], color=line.get_facecolor()[0])
            for k, (x, y) in zip(keys, points):
                ax.annotate(",".join(f"{n}={v:g}" for n, v in k[2]), (x, y), fontsize=6)
        ax.set_xlabel("median input movement Σ|Δq| [m³/s]")
        ax.set_ylabel("median IAE [m s]")
        ax.set_title("tuning grid: IAE against input movement (lines: Pareto fronts)")
        ax.legend()
        save(fig, "pareto.png")
    return written
