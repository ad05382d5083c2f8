"""Configuration of FSD as frozen dataclasses with paper-matching defaults and named presets.

Presets are data (`PRESETS`): `paper` follows the paper's Waymo/AV2 settings (4 SST blocks of width 128),
`cpu` keeps every component but is sized for a 2-core CPU, `tiny` is for tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

from fsd.structures import CLASS_NAMES

Variant = Literal["plain", "agg", "nogc", "full"]


@dataclass(frozen=True)
class VoxelConfig:
    """Dynamic voxelization (Sec. 3.1): voxel size and the model's point-cloud range, metres."""

    voxel_size: tuple[float, float, float] = (0.32, 0.32, 6.0)  # pillars, as the paper's SST encoder
    pc_range: tuple[float, float, float, float, float, float] = (-204.8, -204.8, -1.0, 204.8, 204.8, 5.0)
    vfe_channels: tuple[int, ...] = (64, 64)  # DynamicVFE point-MLP widths, each followed by max pooling
    norm: Literal["ln", "bn"] = "bn"  # BatchNorm as the official DynamicVFE (folded into the linear at test)
    # points above or below pc_range's z bounds are moved onto them (kept) instead of dropped, so a cloud lifted
    # by a centimetre keeps the same points (a hard z crop let tall structure in and out of the pillars there:
    # docs/TRAINING.md); False: the hard crop the checkpoints before it were trained and tuned with
    z_clamp: bool = False


@dataclass(frozen=True)
class EncoderConfig:
    """SST-style single-stride sparse regional attention (Sec. 3.1, SST)."""

    d_model: int = 128
    num_heads: int = 8
    num_blocks: int = 4  # each block = one regular + one shifted-window layer
    ffn_dim: int = 256
    window: tuple[int, int] = (12, 12)  # voxels per window in x and y; shifted layers move by half
    grouping: Literal["bucket", "flat"] = "bucket"  # padded token-count buckets, or equal-size flat groups
    buckets: tuple[int, ...] = (16, 32, 64, 144)  # bucket lengths; windows above the last are split
    flat_group: int = 64  # tokens per group when grouping == "flat"
    # flat groups are cut per block of flat_block x flat_block windows (0: per sample, the first recipe),
    # so a voxel more or less moves the groups of its block only (fsd.ops.window.flat_groups)
    flat_block: int = 0
    dropout: float = 0.0


@dataclass(frozen=True)
class HeadConfig:
    """Per-point segmentation + voting head (Sec. 3.2)."""

    hidden: tuple[int, ...] = (128, 128)
    norm: Literal["ln", "bn"] = "bn"  # BatchNorm as the official VoteSegHead (folded into the linear at test)
    focal_gamma: float = 3.0  # official seg focal loss: gamma 3, alpha 0.8 (weights the rare foreground up)
    focal_alpha: float = 0.8
    # "focal": K sigmoid scores (the official Waymo recipe; a point may score high for several classes);
    # "softmax": one label per point over background + K classes (the official AV2 recipe; valid because
    # boxes never overlap), cross entropy with a low background weight
    seg_loss: Literal["focal", "softmax"] = "focal"
    bg_weight: float = 0.1  # softmax only: class weight of background (official AV2: 0.1)
    # softmax only: weight of each class's foreground points (empty: 1 for every class); a car has tens of times
    # the points of a pedestrian, so per point the small classes hardly count
    class_weight: tuple[float, ...] = ()
    # "sqrt": L1 on sign(d)sqrt|d| codes (official); "metric": L1 in metres divided by the object's size scale
    # (half its BEV diagonal, at least 0.5 m), so a truck's 2 m error counts like a car's 1 m error
    vote_loss: Literal["sqrt", "metric"] = "sqrt"


@dataclass(frozen=True)
class GroupingConfig:
    """Instance Point Grouping (Sec. 3.2): per-class thresholds and class-aware CCL, one entry per class."""

    score_thresh: tuple[float, ...] = (0.3, 0.3, 0.3, 0.25, 0.25)  # car, truck, bus, ped, cyclist
    cluster_cell: tuple[float, ...] = (0.3, 0.5, 0.5, 0.05, 0.2)  # BEV cell for vote pre-voxelization, m
    link_dist: tuple[float, ...] = (0.6, 1.0, 1.0, 0.1, 0.4)  # CCL xy link distance, m
    min_votes_per_cell: int = 2  # cells with fewer votes are discarded
    warmup_topk: tuple[int, ...] = (600, 300, 300, 200, 200)  # training warm-up: top-k per class per batch
    warmup_steps: int = 4000  # steps of top-k foreground before thresholds apply
    buffer: float = 0.3  # threshold buffer after warm-up, decays linearly to 0
    buffer_steps: int = 8000
    max_fg_per_class: int = 8000  # cap of foreground points per class per frame (latency guard)
    max_groups: int = 500  # cap of groups per frame
    cap_by: Literal["size", "score"] = "size"  # which groups the cap keeps: largest, or best mean fg score
    # how a class's foreground over max_fg_per_class is cut: "score" keeps the frame's highest scores (a few near
    # objects with thousands of points can take the whole cap); "voxel" first keeps at most k points per voxel
    # (k in 64, 32, ..., 1, the largest that fits the cap; chosen by a fixed hash), which thins dense near objects
    # and leaves sparse far ones whole, then cuts by score what is still over
    fg_cap: Literal["score", "voxel"] = "score"
    # > 0: with fg_cap "voxel", every voxel keeps at most this many foreground points per class, the same k in
    # every frame (a local rule: what one part of the scene holds never changes what another keeps);
    # 0: k is chosen per frame to fit max_fg_per_class, as above
    fg_voxel_k: int = 0
    # per class: groups of fewer foreground points are dropped before the group cap (empty, 0 or 1: none); a local
    # rule, each group judged by its own size
    min_group_points: tuple[int, ...] = ()


@dataclass(frozen=True)
class SIRConfig:
    """Sparse Instance Recognition (Sec. 3.3, Eq. 1-2)."""

    num_layers: int = 3
    width: int = 128
    gate: Literal["concat", "multiplicative"] = "concat"  # paper: concat offset; official: relMLP gate
    head_hidden: int = 512
    xyz_norm: tuple[float, float, float] = (20.0, 20.0, 4.0)
    # full heading: the box head also predicts a direction vector that picks yaw or yaw + pi of the axis
    # regressed from sin/cos of twice the yaw (loss softplus(-v . heading): no bin boundary)
    direction: bool = False


@dataclass(frozen=True)
class CorrectionConfig:
    """Group correction + SIR2 (Sec. 3.4)."""

    num_layers: int = 6
    width: int = 128
    enlarge: float = 0.5  # added to l, w and h of each proposal, m
    geometry_scale: float = 0.1  # the 13-d point-to-proposal geometry (metres) is multiplied by this
    max_points_per_box: int = 256
    head_hidden: int = 256
    pos_iou: tuple[float, ...] = (0.5, 0.5, 0.5, 0.35, 0.35)  # proposal positive if 3D IoU >= this
    max_proposals: int = 300  # per frame, after stage-1 NMS at test
    train_proposals: int = 256  # per frame in training, by stage-1 score (jittered ground truth is added)
    # "topk": the top train_proposals stage-1 boxes by score; "nms": the test-time path (NMS, then the cap),
    # so stage 2 trains on the proposals it will see. Jittered ground truth is added in both.
    train_mode: Literal["topk", "nms"] = "topk"
    gt_jitter_copies: int = 1  # jittered copies of each ground-truth box added to the training proposals
    # centre jitter as a fraction of the box size (0.1 l, 0.1 w, 0.05 h), else 0.2 m
    jitter_scaled: bool = False
    # full heading in stage 2: a "reversed" logit says whether the object points opposite to its proposal, from
    # the proposal's front-to-back height profile (a car's cabin stands behind its hood) and SIR2's features;
    # training reverses half of the jittered ground-truth proposals so both answers are seen
    direction: bool = False


#: Inference precision of the feature-only stages (InferenceConfig.precision).
Precision = Literal["fp32", "bf16", "auto"]


@dataclass(frozen=True)
class InferenceConfig:
    """Decoding and NMS: FSDConfig.test (formerly TestConfig)."""

    score_thresh: float = 0.1
    nms_iou: float = 0.25
    max_det: int = 300
    ego_radius: float = 0.0  # boxes whose centre lies within this BEV distance of the sensor are dropped, m
    final_score: Literal["iou", "product"] = "iou"  # paper: IoU-branch score; product: sqrt(s1 * iou)
    # inference of the feature-only stages (window attention, segmentation head) in bfloat16 autocast:
    # "auto" uses it where the device runs bf16 matmuls natively (AMX / AVX512-BF16 CPUs, bf16 GPUs), else
    # float32; coordinates, SIR, boxes and scores stay float32. Training ignores it.
    precision: Precision = "fp32"
    # per class, subtracted from group correction's "reversed" logit before it flips a box's heading (empty: 0 for
    # every class); chosen on validation (benchmarks/tune_flip_bias.py)
    flip_bias: tuple[float, ...] = ()
    # the score a detection needs to be reported by default: fsd detect, the service (without --score-thresh)
    # and the real-scan false-positive count; chosen on the real validation split (docs/TRAINING.md)
    report_thresh: float = 0.3


@dataclass(frozen=True)
class LossConfig:
    """Weights of L_sem, L_vote, L_reg, L_cls, L_res, L_iou (Sec. 3.5): FSDConfig.loss (formerly LossWeights)."""

    sem: float = 1.0
    vote: float = 1.0
    cls: float = 1.0
    reg: float = 1.0
    res: float = 1.0
    iou: float = 1.0
    dir: float = 0.2  # direction loss of the full heading (when SIRConfig.direction)
    # shift consistency (fsd train --consistency): on a pair of copies of one cloud, the second moved a few cm
    # in x/y, the squared difference of each point's class probabilities plus the L1 difference of each class's
    # vote code weighted by the point's probability of that class; 0: off (the pairs are not built)
    consistency: float = 0.0


# The old names, kept importable (issue 28). Checkpoints store the config as a dict whose keys are FSDConfig's
# field names ("test", "loss"), never these class names, so files written before the rename load unchanged.
TestConfig = InferenceConfig  # deprecated alias: use InferenceConfig
LossWeights = LossConfig  # deprecated alias: use LossConfig


@dataclass(frozen=True)
class FSDConfig:
    """The whole detector."""

    variant: Variant = "full"
    class_names: tuple[str, ...] = CLASS_NAMES
    in_channels: int = 4  # x, y, z, intensity
    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    grouping: GroupingConfig = field(default_factory=GroupingConfig)
    sir: SIRConfig = field(default_factory=SIRConfig)
    correction: CorrectionConfig = field(default_factory=CorrectionConfig)
    test: InferenceConfig = field(default_factory=InferenceConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    def __post_init__(self) -> None:
        """Per-class settings must have one entry per class (a sixth class would fail deep in grouping)."""
        k = len(self.class_names)
        if k == 0:
            raise ValueError("class_names must name at least one class")
        per_class = {
            "grouping.score_thresh": self.grouping.score_thresh,
            "grouping.cluster_cell": self.grouping.cluster_cell,
            "grouping.link_dist": self.grouping.link_dist,
            "grouping.warmup_topk": self.grouping.warmup_topk,
            "correction.pos_iou": self.correction.pos_iou,
        }
        if self.test.flip_bias:  # empty: no bias
            per_class["test.flip_bias"] = self.test.flip_bias
        if self.grouping.min_group_points:  # empty: no group is too small
            per_class["grouping.min_group_points"] = self.grouping.min_group_points
        if self.head.class_weight:  # empty: 1 for every class
            per_class["head.class_weight"] = self.head.class_weight
            if self.head.seg_loss != "softmax":
                raise ValueError("head.class_weight needs the softmax segmentation loss (head.seg_loss)")
            if any(v <= 0 for v in self.head.class_weight):
                raise ValueError(f"head.class_weight must be positive, got {self.head.class_weight}")
        for name, values in per_class.items():
            if len(values) != k:
                raise ValueError(f"{name} has {len(values)} entries for {k} classes {self.class_names}")
        if self.in_channels < 3:
            raise ValueError(f"in_channels must be >= 3 (x, y, z), got {self.in_channels}")
        if any(v <= 0 for v in self.voxel.voxel_size):
            raise ValueError(f"voxel.voxel_size must be positive, got {self.voxel.voxel_size}")
        if self.test.ego_radius < 0:
            raise ValueError(f"test.ego_radius must be >= 0 m, got {self.test.ego_radius}")

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    def with_variant(self, variant: Variant) -> FSDConfig:
        return replace(self, variant=variant)


PAPER = FSDConfig()

CPU = FSDConfig(
    voxel=VoxelConfig(voxel_size=(0.4, 0.4, 6.0), vfe_channels=(32, 64)),
    encoder=EncoderConfig(d_model=64, num_heads=4, num_blocks=2, ffn_dim=128, grouping="flat", flat_group=64),
    head=HeadConfig(hidden=(64, 64), seg_loss="softmax", vote_loss="metric"),
    grouping=GroupingConfig(
        score_thresh=(0.5, 0.5, 0.5, 0.4, 0.4),  # softmax probabilities (re-tuned on validation)
        cap_by="score",  # by size, the cap dropped every group of some cars and pedestrians
        # coarser vote cells and links than the paper's for ped/cyclist/large vehicles: 0.4 m pillars vote less
        # precisely (a first run's pedestrian votes spread ~0.15 m, so 5 cm cells rarely held 2 votes)
        cluster_cell=(0.3, 0.5, 0.5, 0.1, 0.2),
        link_dist=(0.6, 1.5, 1.5, 0.25, 0.4),
        max_fg_per_class=4000,
        max_groups=200,
        warmup_steps=300,
        buffer_steps=600,
    ),
    sir=SIRConfig(width=64, head_hidden=128, direction=True),
    correction=CorrectionConfig(
        width=64,
        num_layers=6,
        head_hidden=128,
        max_proposals=150,
        train_proposals=64,
        max_points_per_box=64,
        pos_iou=(0.45, 0.35, 0.35, 0.35, 0.35),  # official car/ped/cyc; looser for large vehicles
        train_mode="nms",
        gt_jitter_copies=2,
        jitter_scaled=True,
    ),
    test=InferenceConfig(ego_radius=2.5, precision="auto"),
    loss=LossConfig(sem=3.0, res=2.0),  # official AV2 softmax seg weight 3, stage-2 residual weight 2
)

TINY = FSDConfig(
    # LayerNorm in the point layers: a few-hundred-step overfit never settles BatchNorm running statistics
    voxel=VoxelConfig(voxel_size=(0.4, 0.4, 6.0), vfe_channels=(16, 32), norm="ln"),
    encoder=EncoderConfig(d_model=32, num_heads=2, num_blocks=1, ffn_dim=64, grouping="bucket"),
    head=HeadConfig(hidden=(32, 32), norm="ln"),
    grouping=GroupingConfig(max_fg_per_class=2000, max_groups=100, warmup_steps=20, buffer_steps=20),
    sir=SIRConfig(width=32, head_hidden=64),
    correction=CorrectionConfig(
        width=32, num_layers=2, head_hidden=64, max_proposals=100, train_proposals=32
    ),
)

PRESETS: dict[str, FSDConfig] = {"paper": PAPER, "cpu": CPU, "tiny": TINY}


def config_to_dict(cfg: FSDConfig) -> dict:
    """Plain nested dict of a config (for checkpoints)."""
    from dataclasses import asdict

    return asdict(cfg)


def config_from_dict(data: dict) -> FSDConfig:
    """Rebuild an FSDConfig from config_to_dict output; lists become tuples."""
    from dataclasses import fields

    def build(cls, values: dict):
        kwargs = {}
        if cls in (VoxelConfig, HeadConfig) and "norm" not in values:
            values = {**values, "norm": "ln"}  # checkpoints from before the field used LayerNorm
        for f in fields(cls):
            if f.name not in values:
                continue
            v = values[f.name]
            sub = _SECTIONS.get(f.name)
            if sub is not None and cls is FSDConfig:
                v = build(sub, v)
            elif isinstance(v, list):
                v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
            kwargs[f.name] = v
        return cls(**kwargs)

    return build(FSDConfig, data)


_SECTIONS = {
    "voxel": VoxelConfig,
    "encoder": EncoderConfig,
    "head": HeadConfig,
    "grouping": GroupingConfig,
    "sir": SIRConfig,
    "correction": CorrectionConfig,
    "test": InferenceConfig,
    "loss": LossConfig,
}
