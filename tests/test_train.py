"""Training: a run interrupted and resumed ends with exactly the weights of an uninterrupted run."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from fsd.config import PRESETS
from fsd.data.sources import SimTrainSource
from fsd.sim import SimConfig
from fsd.train import TrainConfig, train

SIM = replace(SimConfig.training(), scene_range_m=25.0, max_range_m=30.0, max_rays=8000)
CFG = replace(PRESETS["tiny"], grouping=replace(PRESETS["tiny"].grouping, warmup_steps=2, buffer_steps=2))


def _weights(path):
    return torch.load(path, map_location="cpu", weights_only=False)["model"]


@pytest.fixture
def one_thread():
    """Multi-threaded CPU reductions are not bitwise reproducible even between two uninterrupted runs;
    with one thread every kernel is deterministic, so resume must be exact."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_resume_gives_identical_weights(tmp_path, one_thread):
    source = SimTrainSource(3, SIM, augment=True, db_frames=3)
    tcfg = TrainConfig(steps=4, batch_size=1, num_frames=3, ckpt_every=100, log_every=1, lr=1e-3)
    full = train(CFG, source, tmp_path / "full", tcfg, progress=False)
    train(CFG, source, tmp_path / "split", tcfg, progress=False, stop_after=2)
    assert torch.load(tmp_path / "split" / "last.pt", weights_only=False)["step"] == 2
    resumed = train(CFG, source, tmp_path / "split", tcfg, progress=False)
    a, b = _weights(full), _weights(resumed)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"parameter {k} differs after resume"
    log = (tmp_path / "split" / "log.csv").read_text().splitlines()
    assert log[0].startswith("step,loss,loss_sem") and len(log) == 5  # header + 4 steps


def test_training_changes_weights(tmp_path):
    source = SimTrainSource(2, SIM, augment=False)
    tcfg = TrainConfig(steps=2, batch_size=1, num_frames=2, ckpt_every=100, lr=1e-3)
    torch.manual_seed(tcfg.seed)
    from fsd.model.fsd import FSD

    init = FSD(CFG).state_dict()
    out = _weights(train(CFG, source, tmp_path / "run", tcfg, progress=False))
    changed = [k for k in init if not torch.equal(init[k], out[k])]
    assert len(changed) > len(init) // 2


def test_fine_tune_starts_from_init_weights_and_offsets_the_schedule(tmp_path, one_thread):
    source = SimTrainSource(2, SIM, augment=False)
    first = train(
        CFG, source, tmp_path / "a", TrainConfig(steps=2, batch_size=1, num_frames=2), progress=False
    )
    ckpt = torch.load(first, weights_only=False)
    assert ckpt["total_steps"] == 2
    tune = TrainConfig(steps=2, batch_size=1, num_frames=2, lr=1e-3, init=str(first), step_offset=2, seed=5)
    seen = []
    from fsd.model.fsd import FSD

    class Spy(FSD):
        def forward(self, batch, targets=None):
            if targets is not None:
                seen.append(targets.step)
            return super().forward(batch, targets)

    # with a zero learning rate the fine-tune must end exactly at the init weights
    frozen = replace(tune, lr=0.0)
    out = train(CFG, source, tmp_path / "frozen", frozen, progress=False, model_factory=Spy)
    a, b = _weights(first), _weights(out)
    assert all(torch.equal(a[k], b[k]) for k in a if "running" not in k and "num_batches" not in k)
    assert seen == [3, 4]  # the foreground schedule continues after the init run's 2 steps
    assert torch.load(out, weights_only=False)["total_steps"] == 4


def test_train_only_a_new_head_keeps_every_other_weight_and_statistic(tmp_path, one_thread):
    source = SimTrainSource(2, SIM, augment=False)
    first = train(
        CFG, source, tmp_path / "a", TrainConfig(steps=2, batch_size=1, num_frames=2), progress=False
    )
    with_head = replace(CFG, correction=replace(CFG.correction, direction=True))
    base = _weights(first)
    tune = TrainConfig(
        steps=3,
        batch_size=1,
        num_frames=2,
        lr=1e-2,
        init=str(first),
        step_offset=2,
        train_only="correction.flip",
    )
    out = _weights(train(with_head, source, tmp_path / "b", tune, progress=False))
    new = [k for k in out if k not in base]
    assert new and all(k.startswith("correction.flip.") for k in new)
    for k, v in base.items():  # weights and BatchNorm/LayerNorm statistics outside the head are untouched
        assert torch.equal(v, out[k]), k
    # a model whose missing weights are outside the trained module is refused
    wider = replace(with_head, sir=replace(with_head.sir, direction=not with_head.sir.direction))
    with pytest.raises(ValueError, match="does not match"):
        train(wider, source, tmp_path / "c", tune, progress=False)


def test_train_overrides_set_the_flat_block_and_the_direction_head():
    from fsd.tasks import train_overrides

    base = PRESETS["cpu"]
    assert train_overrides(base) == base
    out = train_overrides(base, stage2_direction=True, flat_block=8)
    assert out.encoder.flat_block == 8 and out.correction.direction
    assert replace(out, encoder=base.encoder, correction=base.correction) == base  # nothing else changes
    assert train_overrides(out, flat_block=0).encoder.flat_block == 0
    with pytest.raises(SystemExit, match="flat-block"):
        train_overrides(base, flat_block=-1)
    weighted = train_overrides(base, seg_class_weight="1,1,1,3,3")
    assert weighted.head.class_weight == (1.0, 1.0, 1.0, 3.0, 3.0)
    assert replace(weighted, head=base.head) == base
    for bad in ("1,2", "1,1,1,x,3", "1,1,1,0,3"):
        with pytest.raises(SystemExit, match="seg-class-weight"):
            train_overrides(base, seg_class_weight=bad)


def test_train_overrides_set_the_stage2_training_sample():
    from fsd.tasks import train_overrides

    base = PRESETS["cpu"]
    out = train_overrides(base, train_proposals=256, gt_jitter_copies=4)
    assert (out.correction.train_proposals, out.correction.gt_jitter_copies) == (256, 4)
    assert replace(out, correction=base.correction) == base  # nothing else changes
    assert train_overrides(base, gt_jitter_copies=0).correction.gt_jitter_copies == 0
    with pytest.raises(SystemExit, match="train-proposals 0"):
        train_overrides(base, train_proposals=0)
    with pytest.raises(SystemExit, match="gt-jitter-copies -1"):
        train_overrides(base, gt_jitter_copies=-1)


def test_init_modules_loads_only_the_shared_stage_and_trains_the_rest_fresh(tmp_path, one_thread):
    """The Table 5 ablation's protocol: every variant takes the same stage 1 (voxel encoder, backbone,
    segmentation) from one checkpoint, frozen, and trains its own recognition stage from a fresh start."""
    from fsd.model.fsd import FSD

    source = SimTrainSource(2, SIM, augment=False)
    first = _weights(
        train(CFG, source, tmp_path / "a", TrainConfig(steps=2, batch_size=1, num_frames=2), progress=False)
    )
    shared = ("vfe.", "encoder.", "seg_head.")
    agg = CFG.with_variant("agg")
    tune = TrainConfig(
        steps=2,
        batch_size=1,
        num_frames=2,
        lr=0.0,  # no update: the weights are exactly what the fine-tune started from
        init=str(tmp_path / "a" / "model.pt"),
        init_modules="vfe,encoder,seg_head",
        train_only="agg,box_head",
        seed=9,
    )
    torch.manual_seed(tune.seed)
    fresh = FSD(agg).state_dict()
    out = _weights(train(agg, source, tmp_path / "b", tune, progress=False))
    assert any(k.startswith("agg.") for k in out)
    for k, v in out.items():
        if k.startswith(shared):
            assert torch.equal(v, first[k]), k  # loaded, and frozen statistics kept
        else:
            assert torch.equal(v, fresh[k]), k  # never taken from the checkpoint
    # the trained modules do learn, the shared ones stay frozen
    moving = replace(tune, lr=1e-2, steps=3)
    out = _weights(train(agg, source, tmp_path / "c", moving, progress=False))
    assert all(torch.equal(out[k], first[k]) for k in out if k.startswith(shared))
    assert any(not torch.equal(out[k], fresh[k]) for k in out if k.startswith(("agg.", "box_head.")))
    # a listed module that does not match the model is refused
    plain = CFG.with_variant("plain")
    with pytest.raises(ValueError, match="does not match"):
        train(plain, source, tmp_path / "d", replace(tune, train_only="voxel_head"), progress=False)


def test_mixed_source_draws_real_frames_at_its_share_and_keeps_them_labelled():
    import numpy as np

    from fsd.data.sources import MixedTrainSource

    sim = SimTrainSource(2, SIM, augment=True, db_frames=2)
    real = [replace(sim.frame(0), name="real/0"), replace(sim.frame(1), name="real/1")]
    mixed = MixedTrainSource(sim, real, real_share=0.5)
    draws = [mixed(i % 2, np.random.default_rng([7, i])) for i in range(40)]
    real_draws = sum(f.name.startswith("real/") for f in draws)
    assert 10 <= real_draws <= 30  # about half (binomial, fixed generators)
    assert all(len(f.boxes) >= 1 for f in draws if f.name.startswith("real/"))
    a = mixed(0, np.random.default_rng([7, 3]))
    b = mixed(0, np.random.default_rng([7, 3]))
    np.testing.assert_array_equal(a.points, b.points)  # deterministic per generator
    only_real = MixedTrainSource(sim, real, real_share=1.0, augment=False)
    assert {only_real(0, np.random.default_rng(i)).name for i in range(10)} <= {"real/0", "real/1"}
    with pytest.raises(ValueError, match="real_share"):
        MixedTrainSource(sim, real, real_share=0.0)


def test_train_cli_refuses_a_bad_data_spec(tmp_path, capsys):
    """A bad --data is a user mistake: one line on stderr naming it, exit status 2 (issue 26, point 6)."""
    from fsd.cli import main

    for spec in ("kitti:x", "sim+", "sim+sim:test"):
        assert (
            main(["train", "--preset", "tiny", "--data", spec, "--steps", "1", "--out", str(tmp_path)]) == 2
        )
        err = capsys.readouterr().err
        assert err.startswith(f"fsd train: --data {spec!r}: ") and err.count("\n") == 1, err
    assert main(["train", "--preset", "tiny", "--data", f"sim+av1-train:{tmp_path}/none", "--steps", "1",
                 "--num-frames", "2", "--out", str(tmp_path)]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert err.startswith("fsd train: --data ") and "does not exist" in err and err.count("\n") == 1, err


def test_dense_counterpart_fine_tunes_from_its_checkpoint_with_its_own_grid(tmp_path, one_thread):
    """`fsd train --init DENSE.pt` continues the dense counterpart (its grid and range as trained, whatever
    --dense-range says), so it can get the same real-mix recipe as FSD; an FSD variant cannot start from it."""
    from fsd.cli import main

    first, second = tmp_path / "a", tmp_path / "b"
    common = ["--steps", "1", "--num-frames", "2", "--threads", "1"]
    assert main(["train", "--preset", "tiny", "--variant", "dense", "--dense-range", "20", *common,
                 "--out", str(first)]) == 0  # fmt: skip
    assert (
        main(["train", "--init", str(first / "model.pt"), *common, "--lr", "1e-4", "--out", str(second)]) == 0
    )
    a = torch.load(first / "model.pt", map_location="cpu", weights_only=False)
    b = torch.load(second / "model.pt", map_location="cpu", weights_only=False)
    assert "dense" in b and b["dense"] == a["dense"]
    assert b["config"]["voxel"]["pc_range"] == a["config"]["voxel"]["pc_range"]
    assert tuple(a["config"]["voxel"]["pc_range"])[3] == 20.0
    assert b["total_steps"] == a["total_steps"] + 1
    assert main(["train", "--init", str(first / "model.pt"), "--variant", "full", *common,
                 "--out", str(tmp_path / "c")]) == 2  # fmt: skip


def test_mixed_sim_source_alternates_worlds_by_index():
    """`fsd train --sim mixed`: even pool indices come from the first world, odd ones from the second."""
    import numpy as np

    from fsd.data.sources import AlternatingSimSource

    sparse = replace(SIM, max_rays=2000)
    a, b = SimTrainSource(2, sparse, augment=False), SimTrainSource(2, SIM, augment=False)
    mixed = AlternatingSimSource(a, b)
    rng = np.random.default_rng(0)
    assert torch.equal(torch.as_tensor(mixed(0, rng).points), torch.as_tensor(a.frame(0).points))
    assert torch.equal(torch.as_tensor(mixed(1, rng).points), torch.as_tensor(b.frame(1).points))
    assert len(a.frame(0).points) <= 2000 < len(b.frame(1).points)
    c = SimTrainSource(3, replace(SIM, max_rays=1000), augment=False)
    three = AlternatingSimSource(a, b, c)  # `--sim training,native,training`: world i mod 3
    for i, world in ((0, a), (1, b), (2, c)):
        assert torch.equal(torch.as_tensor(three(i, rng).points), torch.as_tensor(world.frame(i).points))
    with pytest.raises(ValueError, match="at least two worlds"):
        AlternatingSimSource(a)


def test_sim_worlds_reads_names_and_lists():
    from fsd.tasks import sim_worlds

    assert sim_worlds("mixed") == ["training", "native"]
    assert sim_worlds("native") == ["native"]
    assert sim_worlds("training, training,native") == ["training", "training", "native"]
    for bad in ("mixed,native", "", "dense"):
        with pytest.raises(SystemExit, match="comma-separated list"):
            sim_worlds(bad)
