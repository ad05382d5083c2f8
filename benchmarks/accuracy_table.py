"""Print the accuracy tables of docs/BENCHMARKS.md and docs/TRAINING.md from `fsd eval` metrics JSONs.

    .venv/bin/python benchmarks/accuracy_table.py NAME=docs/metrics/a.json NAME2=docs/metrics/b.json ...

One markdown row per model: car / truck / bus 3D AP@0.5, pedestrian / cyclist 3D AP@0.25, car centre AP, and the
paper's vehicle-length breakdown (class-agnostic vehicle 3D AP@0.5 by ground-truth length), all in %.
With --per-class, the per-class table of one model instead.
"""

from __future__ import annotations

import argparse
import json

COLUMNS = [
    ("car 3D@0.5", ("car", "ap_3d", "0.5")),
    ("truck 3D@0.5", ("truck", "ap_3d", "0.5")),
    ("bus 3D@0.5", ("bus", "ap_3d", "0.5")),
    ("ped 3D@0.25", ("pedestrian", "ap_3d", "0.25")),
    ("cyclist 3D@0.25", ("cyclist", "ap_3d", "0.25")),
    ("car centre AP", ("car", "ap_center", None)),
]
LENGTHS = ["[0,4)", "[4,8)", "[8,12)", "[12,inf)"]


def pct(x: float) -> str:
    return f"{100 * x:.1f}"


def model_row(name: str, metrics: dict) -> str:
    cells = []
    for _, (cls, key, thr) in COLUMNS:
        v = metrics["classes"][cls][key]
        cells.append(pct(v if thr is None else v[thr]))
    cells += [pct(metrics["length_breakdown"][k]) for k in LENGTHS]
    return f"| {name} | " + " | ".join(cells) + " |"


def heading(entry: dict, key: str) -> str:
    """A heading share of a class entry in %, or '-' (metrics written before heading stats existed)."""
    value = (entry.get("heading") or {}).get(key)
    return "-" if value is None else pct(value)


def per_class(metrics: dict) -> list[str]:
    rows = [
        "| class | num_gt | 3D@0.25 | 3D@0.5 | 3D@0.7 | BEV@0.5 | centre AP (AV2-style) | heading < 30 deg "
        "| flipped > 150 deg |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for cls, m in metrics["classes"].items():
        a3, ab = m["ap_3d"], m["ap_bev"]
        rows.append(
            f"| {cls} | {m['num_gt']} | {pct(a3['0.25'])} | {pct(a3['0.5'])} | {pct(a3['0.7'])} | "
            f"{pct(ab['0.5'])} | {pct(m['ap_center'])} | {heading(m, 'within_30deg')} | "
            f"{heading(m, 'flipped_150deg')} |"
        )
    return rows


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", help="NAME=metrics.json")
    ap.add_argument("--per-class", action="store_true")
    args = ap.parse_args(argv)
    pairs = [m.split("=", 1) if "=" in m else (m, m) for m in args.models]
    if args.per_class:
        for name, path in pairs:
            print(f"{name}:")
            print("\n".join(per_class(json.loads(open(path).read()))))
        return
    header = ["model"] + [c for c, _ in COLUMNS] + [f"vehicles {LENGTHS[0]}"] + LENGTHS[1:]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for name, path in pairs:
        print(model_row(name, json.loads(open(path).read())))


if __name__ == "__main__":
    main()
