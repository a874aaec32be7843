"""``python -m tank_bringup_scripts.identify BAG_OR_CSV ... --out tank_identified.yaml``: the tank's
parameters from recorded experiments (:mod:`tank_bringup_scripts.identification`).

Input: rosbag2 directories of a run (``level`` and ``applied_inlet_flow`` of the tank's
namespace: the applied flow published at sample k+1 is the flow of [t_k, t_{k+1})), a sample
the recording lost splits it into two records; or CSV files with the columns ``t_s``,
``level_m`` and ``inlet_flow_m3s`` (the flow from t_k on), as ``simulate --csv`` writes them.
Several inputs: the last one validates; one: its last ``--holdout`` does. Output: ``--out``, the
design ``tank.yaml`` (or the ``--params-file`` files) with the fitted values, each estimate's 95 %
interval in a comment; ``--figure`` (default: beside ``--out``) the fit and the validation.
Exits 3 if the data does not excite a parameter (it names which).
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

import numpy as np

from tank_bringup_scripts.identification import (
    DEFAULT_FIT, FITTABLE, MAX_RELATIVE_INTERVAL, Identification, NotExcited, Record, identify,
)
from tank_plant.model import TankParameters, load_tank_parameters

UNITS = {"valve_coefficient": "m^2.5/s", "radius_bottom": "m", "radius_top": "m", "disturbance": "m^3/s"}


def read_csv(path: Path) -> list[Record]:
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        missing = {"t_s", "level_m", "inlet_flow_m3s"} - set(reader.fieldnames or ())
        if missing:
            raise ValueError(f"{path}: no column {', '.join(sorted(missing))}")
        rows = [(float(r["t_s"]), float(r["level_m"]), float(r["inlet_flow_m3s"])) for r in reader]
    t, y, u = (np.array(c) for c in zip(*rows)) if rows else (np.array([]),) * 3
    return [Record(t, y, u)]


def read_bag(path: Path, namespace: str, sample_time: float) -> list[Record]:
    """The records of a bag: (level at t_k, the applied flow of [t_k, t_{k+1})), split where a
    sample is missing."""
    from rosbags.rosbag2 import Reader

    from tank_bringup_scripts.bag_io import TYPESTORE

    level_topic, flow_topic = f"{namespace}/level", f"{namespace}/applied_inlet_flow"
    samples: list[tuple[int, float | None, float | None]] = []  # (log time, level, flow)
    with Reader(path) as reader:
        connections = [c for c in reader.connections if c.topic in (level_topic, flow_topic)]
        if {c.topic for c in connections} != {level_topic, flow_topic}:
            raise ValueError(f"{path}: needs the topics {level_topic} and {flow_topic}")
        pending_flow = None
        for connection, stamp, raw in reader.messages(connections=connections):
            value = float(TYPESTORE.deserialize_cdr(raw, connection.msgtype).data)
            if connection.topic == flow_topic:
                pending_flow = value
            else:
                samples.append((stamp, value, pending_flow))
                pending_flow = None
    if not samples:
        raise ValueError(f"{path}: no levels in {level_topic}")
    t0 = samples[0][0]
    k = [round((s[0] - t0) / 1e9 / sample_time) for s in samples]
    records, start = [], 0
    for i in range(1, len(samples) + 1):
        if i == len(samples) or k[i] != k[i - 1] + 1 or samples[i][2] is None:
            # levels start..i-1; the flow of [t_j, t_j+1) came with level j+1
            if i - 1 - start >= 10:
                t = np.array(k[start:i - 1], dtype=float) * sample_time
                y = np.array([s[1] for s in samples[start:i - 1]])
                u = np.array([s[2] for s in samples[start + 1:i]])
                records.append(Record(t, y, u))
            start = i
    if not records:
        raise ValueError(f"{path}: no stretch of 10 consecutive samples")
    return records


def read_records(paths: list[Path], namespace: str, sample_time: float) -> list[Record]:
    records = []
    for path in paths:
        if path.is_dir():
            records += read_bag(path, namespace, sample_time)
        elif path.suffix.lower() == ".csv":
            records += read_csv(path)
        else:
            raise ValueError(f"{path}: neither a bag directory nor a .csv file")
    return records


def tank_yaml(result: Identification, files: list[str]) -> str:
    """A tank.yaml with the fitted values (the rest as in ``files``), intervals in comments."""
    p, fitted = result.params, {e.name: e for e in result.estimates}
    lines = ["# Identified by python -m tank_bringup_scripts.identify (95 % confidence intervals; residual RMS "
             f"{result.residual_rms * 1e3:.3f} mm, validation RMS {result.validation_rms * 1e3:.3f} mm).",
             f"# Base: {', '.join(files) or 'tank_plant/config/tank.yaml'}.",
             f"# Constant inflow disturbance beside: {fitted['disturbance'].value:.6g} "
             f"± {fitted['disturbance'].half_width:.2g} m^3/s (the estimator estimates its own).",
             "/**:", "  ros__parameters:", "    tank:"]
    table = TankParameters.table()
    for field_name, spec in table.items():
        if not spec.name.startswith("tank."):
            continue
        key = spec.name.split(".", 1)[1]
        value = getattr(p, field_name)
        note = f"  # ± {fitted[key].half_width:.3g} {UNITS[key]} (95 %)" if key in fitted else ""
        lines.append(f"      {key}: {value!r}{note}")
    lines.append(f"    sample_time: {p.T_s!r}")
    return "\n".join(lines) + "\n"


def draw(result: Identification, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_h, ax_r) = plt.subplots(2, 1, sharex=True, figsize=(9, 6), constrained_layout=True)
    for i, (seg, model) in enumerate(zip(result.segments, result.fitted)):
        ax_h.plot(seg.t, seg.level, ".", color="0.6", markersize=2, label="measured" if i == 0 else None)
        ax_h.plot(seg.t, model, color="tab:blue", label="model (fit)" if i == 0 else None)
        ax_r.plot(seg.t, (seg.level - model) * 1e3, ".", color="tab:blue", markersize=2)
    if result.validation is not None:
        v = result.validation
        ax_h.plot(v.t, v.level, ".", color="0.3", markersize=2, label="measured (validation)")
        ax_h.plot(v.t, result.predicted, color="tab:orange", label="model (validation, not fitted)")
        ax_r.plot(v.t, (v.level - result.predicted) * 1e3, ".", color="tab:orange", markersize=2)
    ax_h.set_ylabel("level [m]")
    ax_r.set_ylabel("residual [mm]")
    ax_r.set_xlabel("t [s]")
    ax_h.legend(loc="upper right")
    title = ", ".join(f"{e.name} = {e.value:.5g} ± {e.half_width:.2g}" for e in result.estimates)
    ax_h.set_title(f"{title}\nRMS fit {result.residual_rms * 1e3:.3f} mm, validation {result.validation_rms * 1e3:.3f} mm",
                   fontsize=9)
    for ax in (ax_h, ax_r):
        ax.grid(True, alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m tank_bringup_scripts.identify", description=__doc__.splitlines()[0])
    parser.add_argument("inputs", type=Path, nargs="+", metavar="BAG_OR_CSV")
    parser.add_argument("--out", type=Path, required=True, help="the identified tank.yaml to write")
    parser.add_argument("--fit", nargs="+", choices=FITTABLE, default=list(DEFAULT_FIT), help="parameters to fit")
    parser.add_argument("--params-file", action="append", default=[], metavar="YAML",
                        help="the design tank (default tank_plant/config/tank.yaml): start values, the rest")
    parser.add_argument("--namespace", default="/tank", help="the tank's namespace in the bags")
    parser.add_argument("--holdout", type=float, default=0.25, help="with one input: the fraction kept to validate")
    parser.add_argument("--max-interval", type=float, default=MAX_RELATIVE_INTERVAL,
                        help="refuse a parameter whose 95 %% half-width exceeds this fraction of its value")
    parser.add_argument("--figure", type=Path, help="the fit's figure (default: --out with .png)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        base = load_tank_parameters(*args.params_file)
        records = read_records(args.inputs, args.namespace.rstrip("/"), base.T_s)
        if any(abs(r.sample_time - base.T_s) > 1e-6 * base.T_s for r in records):
            raise ValueError(f"the records' sample time is not the tank's sample_time ({base.T_s} s)")
        result = identify(records, base, tuple(args.fit), args.holdout, args.max_interval)
    except NotExcited as exc:
        print(f"identify: refused: {exc}", file=sys.stderr)
        return 3
    except (OSError, ValueError) as exc:
        parser.error(str(exc))
    for e in result.estimates:
        lo, hi = e.interval
        print(f"{e.name:18s} {e.value:.6g} {UNITS[e.name]}   95 % [{lo:.6g}, {hi:.6g}]")
    print(f"residual RMS {result.residual_rms * 1e3:.3f} mm on {sum(len(s.t) for s in result.segments)} samples; "
          f"validation RMS {result.validation_rms * 1e3:.3f} mm"
          + (f" on {len(result.validation.t)} samples not fitted" if result.validation is not None else ""))
    args.out.write_text(tank_yaml(result, args.params_file))
    figure = args.figure or args.out.with_suffix(".png")
    draw(result, figure)
    print(f"tank: {args.out}\nfigure: {figure}")
    return 0 if math.isfinite(result.residual_rms) else 1


if __name__ == "__main__":
    sys.exit(main())
