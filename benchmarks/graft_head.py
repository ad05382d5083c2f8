"""Graft one module's weights from a donor checkpoint onto another checkpoint of the same architecture.

    .venv/bin/python benchmarks/graft_head.py --base runs/cpu_v4/model.pt --donor runs/flip_late/model.pt \
        --module correction.flip --out runs/cpu_v4_grafted.pt

Used to warm-start a head trained on an earlier checkpoint (fsd train --train-only) on the finished detector:
the base keeps all its weights, the donor's weights under --module are added (or replace the base's), and the
base config takes the donor's section that switches the module on (correction.direction for correction.flip).
Then `fsd train --init OUT --train-only MODULE` fine-tunes the grafted head on the base's features.
"""

from __future__ import annotations

import argparse

import torch

SWITCHES = {"correction.flip": ("correction", "direction")}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True)
    ap.add_argument("--donor", required=True)
    ap.add_argument("--module", required=True, choices=sorted(SWITCHES))
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    base = torch.load(args.base, map_location="cpu", weights_only=False)
    donor = torch.load(args.donor, map_location="cpu", weights_only=False)
    prefix = args.module + "."
    grafted = {k: v for k, v in donor["model"].items() if k.startswith(prefix)}
    if not grafted:
        raise SystemExit(f"{args.donor} has no weights under {args.module}")
    base["model"] = {**{k: v for k, v in base["model"].items() if not k.startswith(prefix)}, **grafted}
    section, switch = SWITCHES[args.module]
    base["config"][section][switch] = donor["config"][section][switch]
    base["grafted"] = {"module": args.module, "donor": args.donor}
    torch.save(base, args.out)
    print(f"grafted {len(grafted)} tensors of {args.module} from {args.donor} onto {args.base} -> {args.out}")


if __name__ == "__main__":
    main()
