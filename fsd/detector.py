"""`load_detector` and `Detector.predict`: the API the service and the CLIs build on."""

from __future__ import annotations

import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from fsd import __version__
from fsd.config import PRESETS, FSDConfig, config_from_dict, config_to_dict
from fsd.model.fsd import FSD
from fsd.model.types import FSDOutput, PointBatch
from fsd.structures import Detections

if TYPE_CHECKING:
    from fsd.model.dense import DenseDetector

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"


def make_batch(clouds: list[np.ndarray], in_channels: int, device: torch.device | str) -> PointBatch:
    """Concatenate clouds [N_i, F_i] into a PointBatch with exactly `in_channels` columns.

    Missing channels (e.g. intensity) are zero-filled; extra ones are ignored.
    """
    parts, idx = [], []
    for i, cloud in enumerate(clouds):
        cloud = np.asarray(cloud, dtype=np.float32)
        if cloud.ndim != 2 or cloud.shape[1] < 3:
            raise ValueError(f"cloud {i} must be [N, >=3] (x, y, z, ...), got shape {cloud.shape}")
        if cloud.shape[1] < in_channels:
            cloud = np.pad(cloud, ((0, 0), (0, in_channels - cloud.shape[1])))
        parts.append(cloud[:, :in_channels])
        idx.append(np.full(len(cloud), i, dtype=np.int64))
    points = np.concatenate(parts) if parts else np.zeros((0, in_channels), np.float32)
    batch_idx = np.concatenate(idx) if idx else np.zeros(0, np.int64)
    return PointBatch(
        torch.from_numpy(points).to(device), torch.from_numpy(batch_idx).to(device), len(clouds)
    )


def split_output(out: FSDOutput, batch_size: int, class_names: tuple[str, ...]) -> list[Detections]:
    """One Detections per sample from a batched FSDOutput."""
    boxes = out.boxes.float().cpu().numpy()
    scores = out.scores.float().cpu().numpy()
    labels = out.labels.cpu().numpy().astype(np.int64)
    batch = out.det_batch.cpu().numpy()
    return [
        Detections(boxes[batch == i], scores[batch == i], labels[batch == i], class_names)
        for i in range(batch_size)
    ]


class Detector:
    """A ready, eval-mode FSD with numpy in and `Detections` out.

    On a CPU with several torch threads, a batch of clouds is run as `lanes` concurrent sub-batches, each with
    an equal share of the threads (sample parallelism): the model's work is per point, and most of its kernels
    are too small to keep several threads busy, so whole clouds in parallel use the cores better than the
    threads of one kernel. Every cloud gets the same detections as alone: on CPU each cloud has its own forward
    (see _predict_batch), so its boxes do not depend on the batch, the lanes or the thread count.
    lanes=None picks min(clouds, threads) on CPU and 1 elsewhere; lanes=1 turns it off.
    """

    def __init__(
        self, model: FSD | DenseDetector, preset: str, device: str, source: str, lanes: int | None = None
    ) -> None:
        if lanes is not None and lanes < 1:
            raise ValueError(f"lanes must be >= 1 or None, got {lanes}")
        self.lanes = lanes
        self._pool: ThreadPoolExecutor | None = None
        self._pool_size = 0
        self._pool_lock = threading.Lock()
        self.model = model.eval()
        self.cfg: FSDConfig = model.cfg
        self.preset = preset
        self.device = str(device)
        self.source = source
        self.name = "dense-centerpoint" if _is_dense(model) else f"fsd-{model.cfg.variant}"
        self.version = __version__
        self.class_names = model.cfg.class_names

    def lanes_for(self, num_clouds: int) -> int:
        """How many concurrent sub-batches predict() uses for num_clouds clouds."""
        threads = torch.get_num_threads()
        if self.lanes is None:
            lanes = threads if torch.device(self.device).type == "cpu" else 1
        else:
            lanes = self.lanes
        return max(1, min(lanes, num_clouds, threads))

    def predict(self, clouds: list[np.ndarray]) -> list[Detections]:
        """Detections per cloud [N_i, F] float32 (x, y, z, intensity in [0, 1], canonical frame)."""
        if not clouds:
            return []
        lanes = self.lanes_for(len(clouds))
        if lanes == 1:
            return self._predict_batch(clouds)
        threads = torch.get_num_threads()
        shards = [list(part) for part in np.array_split(np.arange(len(clouds)), lanes)]
        share = max(1, threads // lanes)

        def run(idx: list[int]) -> list[Detections]:
            torch.set_num_threads(share)  # this worker thread's share of the cores
            return self._predict_batch([clouds[i] for i in idx])

        with self._pool_lock:
            if self._pool is None or self._pool_size < lanes:
                if self._pool is not None:
                    self._pool.shutdown(wait=False)
                self._pool = ThreadPoolExecutor(lanes, thread_name_prefix="fsd-lane")
                self._pool_size = lanes
            pool = self._pool
        try:
            results = list(pool.map(run, shards))
        finally:
            torch.set_num_threads(threads)  # the workers changed the process default new threads start with
        return [det for part in results for det in part]

    @torch.inference_mode()
    def _predict_batch(self, clouds: list[np.ndarray]) -> list[Detections]:
        if torch.device(self.device).type == "cpu" and len(clouds) > 1:
            # one forward per cloud on CPU: a batched forward runs its matmuls over more rows, which rounds a
            # few features differently, and the thresholds downstream turn that into other boxes (measured:
            # 15 of 40 simulated frames changed when batched by 2). Per cloud, a frame gets the same boxes at
            # any batch size, lane count and thread count; the lanes above keep the cores busy instead.
            return [det for cloud in clouds for det in self._predict_batch([cloud])]
        batch = make_batch(clouds, self.cfg.in_channels, self.device)
        return split_output(self.model(batch), len(clouds), self.class_names)


def _is_dense(model) -> bool:
    """Whether a model is the dense counterpart (fsd.model.dense.DenseDetector) rather than FSD."""
    from fsd.model.dense import DenseDetector

    return isinstance(model, DenseDetector)


def model_payload(model) -> dict:
    """What a checkpoint needs to rebuild a model: its config (and the dense counterpart's, if any)."""
    from dataclasses import asdict

    payload = {"config": config_to_dict(model.cfg), "model": model.state_dict()}
    if _is_dense(model):
        payload["dense"] = asdict(model.dense_cfg)
    return payload


def build_from_payload(ckpt: dict) -> FSD | DenseDetector:
    """FSD (or the dense counterpart) from a checkpoint payload, weights loaded."""
    cfg = config_from_dict(ckpt["config"])
    if "dense" in ckpt:
        from fsd.model.dense import DenseConfig, DenseDetector

        dense: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in ckpt["dense"].items()}
        model: FSD | DenseDetector = DenseDetector(cfg, DenseConfig(**dense))
    else:
        model = FSD(cfg)
    model.load_state_dict(ckpt["model"])
    return model


def save_checkpoint(path: str | Path, model, preset: str, extra: dict | None = None) -> None:
    """Write {"config", ["dense"], "preset", "model", **extra} with torch.save."""
    payload = {**model_payload(model), "preset": preset}
    payload.update(extra or {})
    torch.save(payload, Path(path))


def read_checkpoint(path: str | Path, device: str = "cpu") -> dict:
    """The payload of an fsd checkpoint file (torch.load). A file that is missing, not one torch.load reads
    or not an fsd checkpoint (no "config" and "model") is a fsd.errors.UserError naming it."""
    import pickle

    from fsd.errors import UserError

    path = Path(path)
    if not path.exists():
        raise UserError(
            f"checkpoint {path} not found; pass a checkpoint path or a preset name ({', '.join(PRESETS)})"
        )
    try:
        ckpt = torch.load(path, map_location=device, weights_only=False)
    except (pickle.UnpicklingError, EOFError, RuntimeError) as exc:
        if isinstance(exc, RuntimeError) and "PytorchStreamReader" not in str(exc):
            raise  # not about the file's bytes (a device, a bug)
        raise UserError(
            f"checkpoint {path} is not a torch checkpoint file ({type(exc).__name__}: {exc})"
        ) from exc
    if not isinstance(ckpt, dict) or not {"config", "model"} <= set(ckpt):
        got = f"keys {sorted(map(str, ckpt))[:6]}" if isinstance(ckpt, dict) else f"a {type(ckpt).__name__}"
        raise UserError(f"checkpoint {path} is not an fsd checkpoint (no 'config' and 'model'; got {got})")
    return ckpt


def load_model(path_or_preset: str, device: str = "cpu") -> tuple[FSD | DenseDetector, str, str]:
    """(model, preset, source) from a checkpoint path or a preset name (its shipped weights if any)."""
    if path_or_preset in PRESETS:
        shipped = WEIGHTS_DIR / f"{path_or_preset}.pt"
        if not shipped.exists():
            warnings.warn(
                f"no shipped weights for preset {path_or_preset!r} ({shipped}); using random initialisation",
                stacklevel=2,
            )
            return FSD(PRESETS[path_or_preset]).to(device), path_or_preset, "random-init"
        path_or_preset = str(shipped)
    path = Path(path_or_preset)
    if not path.exists():
        raise FileNotFoundError(
            f"checkpoint {path} not found; pass a checkpoint path or a preset name ({', '.join(PRESETS)})"
        )
    ckpt = read_checkpoint(path, device)
    model = build_from_payload(ckpt).to(device)
    return model, ckpt.get("preset", "custom"), str(path)


def load_detector(
    path_or_preset: str = "cpu", device: str = "cpu", *, lanes: int | None = None, **overrides: Any
) -> Detector:
    """A ready, eval-mode Detector from a checkpoint path or a preset name (lanes: see Detector)."""
    model, preset, source = load_model(path_or_preset, device)
    if overrides:
        model.cfg = replace(model.cfg, **overrides)
    return Detector(model, preset, device, source, lanes=lanes)
