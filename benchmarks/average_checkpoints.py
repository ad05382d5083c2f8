"""Average the weights of a training run's last kept checkpoints (stochastic weight averaging, after the fact).

Checkpoints of one run, a few hundred steps apart, scatter around a common basin: on the real validation split
one scores high on pedestrians and the next on vehicles. Their mean is usually better than a typical member and
steadier than picking the luckiest one. Floating-point tensors (weights and BatchNorm running statistics) are
averaged; integer ones (BatchNorm step counters) come from the newest checkpoint, as do the config and the
preset. The result is a normal checkpoint for `fsd eval`, `fsd detect`, benchmarks/choose_checkpoint.py --extra
and benchmarks/tune_real.py.

    .venv/bin/python benchmarks/average_checkpoints.py --run runs/cpu_v15_mixed --last 5 \
        --out runs/cpu_v15_mixed/avg_last5.pt
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from choose_checkpoint import kept_checkpoints  # noqa: E402


def average_state(states: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """The element-wise mean of floating-point entries; other entries from the last state. Same keys and
    shapes required."""
    if not states:
        raise ValueError("no checkpoints to average")
    keys = list(states[-1])
    for s in states:
        if list(s) != keys:
            raise ValueError("checkpoints of different architectures (their parameter names differ)")
    out = {}
    for k in keys:
        last = states[-1][k]
        if any(s[k].shape != last.shape for s in states):
            raise ValueError(f"checkpoints of different architectures ({k} has different shapes)")
        if last.is_floating_point():
            acc = torch.zeros_like(last, dtype=torch.float64)
            for s in states:
                acc += s[k].to(torch.float64)
            out[k] = (acc / len(states)).to(last.dtype)
        else:
            out[k] = last.clone()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--run", required=True, help="training run folder with step_*.pt (fsd train --keep-checkpoints)"
    )
    p.add_argument("--last", type=int, default=5, help="how many of the newest kept checkpoints to average")
    p.add_argument("--out", required=True, help="the averaged checkpoint")
    p.add_argument(
        "--max-step",
        type=int,
        default=None,
        help="ignore checkpoints after this step (where a run was stopped)",
    )
    args = p.parse_args(argv)
    ckpts = kept_checkpoints(args.run, args.max_step)
    if args.last < 1:
        raise SystemExit(f"--last {args.last}: must be >= 1")
    if len(ckpts) < args.last:
        raise SystemExit(f"{args.run}: {len(ckpts)} kept checkpoints, fewer than --last {args.last}")
    chosen = ckpts[-args.last :]
    loaded = [torch.load(c, map_location="cpu", weights_only=False) for c in chosen]
    try:
        state = average_state([c["model"] for c in loaded])
    except ValueError as err:
        raise SystemExit(f"{args.run}: {err}") from None
    out = dict(loaded[-1])
    out["model"] = state
    out["averaged_from"] = [c.name for c in chosen]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, args.out)
    print(f"wrote {args.out}: the mean of {', '.join(c.name for c in chosen)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
