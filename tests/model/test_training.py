"""Training options: synthetic-data overrides, frozen sub-networks, widened warm starts."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")


def test_synthetic_overrides_are_checked_by_name():
    from model_export.synth import SynthConfig
    from model_export.train.data import ModuleStream, parse_synth

    assert parse_synth("") == {}
    over = parse_synth("mesh_prob=0.6,plain_prob=0.15")
    assert over == {"mesh_prob": 0.6, "plain_prob": 0.15}
    assert ModuleStream("refiner", 0, synth=over).cfg.mesh_prob == 0.6
    busy = parse_synth("distractors=4:7,max_occlusion=0.5")
    assert busy == {"distractors": (4, 7), "max_occlusion": 0.5}
    assert isinstance(busy["distractors"][0], int)
    sample = ModuleStream("detector", 0, synth=busy).gen(0)
    assert 4 <= sample.n_distractors <= 7 and len(sample.distractor_boxes) == 7
    nested = parse_synth("support.resolution=0.4:0.6,support.effects.blur_prob=1")
    stream = ModuleStream("detector", 0, split="val", synth=nested)
    assert stream.cfg.support.resolution == (0.4, 0.6) and stream.cfg.split == "val"
    assert stream.cfg.support.effects.blur_prob == 1.0
    assert stream.cfg.effects.blur_prob == SynthConfig().effects.blur_prob  # query's own
    assert SynthConfig().support.resolution != (0.4, 0.6)  # the default was not touched
    for bad in ("mesh_probability=0.6", "mesh_prob", "plain_prob=", "support=1",
                "support.distance.x=1", "effects.blur=1"):
        with pytest.raises(ValueError, match="SynthConfig field"):
            parse_synth(bad)


def test_frozen_subnetworks_do_not_move(tmp_path):
    """`--freeze features,detector,selector` trains the refiner alone: the shared FPN and the
    other heads, which the detector and selector were trained with, stay bit-identical."""
    from model_export.nets import Cas6D
    from model_export.nets.config import PROFILES
    from model_export.train.loop import main

    out = tmp_path / "run"
    main(["--out", str(out), "--modules", "refiner", "--batch", "refiner=2", "--steps", "3",
          "--log-every", "1", "--val-every", "100", "--val-batches", "1", "--lr", "1e-2",
          "--freeze", "features,detector,selector", "--threads", "1",
          "--refiner-rot-weight", "3", "--refiner-ce", "0.5", "--synth-refiner", "mesh_prob=0.6"])
    torch.manual_seed(0)  # the loop seeds before building the model: the same initial weights
    init = Cas6D(PROFILES["cpu"]).state_dict()
    trained, ckpt = Cas6D.load(out / "model.pt")
    assert ckpt["provenance"]["freeze"] == "features,detector,selector"
    moved = {k for k, v in trained.state_dict().items()
             if v.is_floating_point() and not torch.equal(v, init[k])}
    assert moved and all(k.startswith("refiner.") for k in moved), sorted(moved)[:5]


def test_a_run_stopped_by_its_time_limit_keeps_its_steps(tmp_path):
    """`--time-limit` ends a run between checkpoints: the steps since the last one are
    saved, so a resume starts there.  Also trains with `--match-translation`: the flag reaches
    the saved config, and the new layers (which start at zero) move."""
    from model_export.nets import Cas6D
    from model_export.train.loop import main

    out = tmp_path / "run"
    main(["--out", str(out), "--modules", "refiner", "--batch", "refiner=2", "--steps", "50",
          "--log-every", "1", "--val-every", "100", "--val-batches", "1", "--lr", "1e-2",
          "--ckpt-every", "100", "--time-limit", "0.02", "--threads", "1",
          "--freeze", "features,detector,selector", "--match-translation"])
    state = torch.load(out / "last.pt", weights_only=False)
    # the limit (1.2 s) is checked before each step and a step takes longer than that
    # here, so one or two steps ran, none of them at a checkpoint step
    assert 1 <= state["step"] < 50
    trained, ckpt = Cas6D.load(out / "model.pt")
    assert ckpt["provenance"]["steps"] == state["step"]
    assert ckpt["provenance"]["match_translation"]
    assert trained.cfg.refiner.match_translation
    assert float(trained.refiner.stages[0].shift.weight.detach().abs().sum()) > 0


def _save_as_before(model, path, section: str, keys):
    """Save `model` with `keys` removed from its config's `section`: a checkpoint as written
    before those options existed."""
    model.save(path)
    ckpt = torch.load(path, weights_only=False)
    for key in keys:
        del ckpt["config"][section][key]
    torch.save(ckpt, path)
    return path


def test_warm_start_into_a_widened_refiner_keeps_its_outputs(tmp_path):
    """A checkpoint without the similarity channels warm-starts the new refiner: the first
    conv gains zero weights for the new channels, so the stage predicts exactly as before;
    the old config (no `similarity` key) still loads as the network it was saved from."""
    from dataclasses import replace

    from model_export.nets import Cas6D
    from model_export.nets.config import PROFILES
    from model_export.train.loop import warm_start

    torch.manual_seed(1)
    cpu = PROFILES["cpu"]
    old_cfg = replace(cpu, refiner=replace(cpu.refiner, similarity=False, match_sizes=()))
    old = Cas6D(old_cfg, pretrained=False)
    path = _save_as_before(old, tmp_path / "old.pt", "refiner", ("similarity", "match_sizes"))
    loaded = Cas6D.load(path)[0].cfg.refiner
    assert loaded.similarity is False and loaded.match_sizes == ()

    new = Cas6D(replace(cpu, refiner=replace(cpu.refiner, match_sizes=())), pretrained=False)
    assert new.cfg.refiner.similarity
    assert ", 3 widened, 0 skipped" in warm_start(new, str(path))  # one first conv per stage
    old.eval(), new.eval()
    rng = np.random.default_rng(0)
    stage_old, stage_new = old.refiner.stages[0], new.refiner.stages[0]
    n, c = stage_old.n, 64
    q = torch.tensor(rng.normal(size=(2, c, 16, 16)), dtype=torch.float32)
    s = torch.tensor(rng.normal(size=(2, 3, c, 16, 16)), dtype=torch.float32)
    qg = torch.tensor(rng.uniform(-1, 1, (2, n**3, 2)), dtype=torch.float32)
    sg = torch.tensor(rng.uniform(-1, 1, (2, 3, n**3, 2)), dtype=torch.float32)
    with torch.no_grad():
        a, b = stage_old(q, s, qg, sg), stage_new(q, s, qg, sg)
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y)


def test_warm_start_into_a_detector_with_adapter_and_colour_keeps_its_outputs(tmp_path):
    """The detector's adapter is a residual block whose last conv starts at zero, and the
    colour map enters the head through zero weights: a warm start from a detector without
    either predicts exactly as before, and an old config (no `adapter` / `colour` keys)
    loads as the network it was saved from."""
    from dataclasses import replace

    from model_export.nets import Cas6D
    from model_export.nets.config import PROFILES
    from model_export.train.loop import warm_start

    torch.manual_seed(2)
    cpu = PROFILES["cpu"]
    old = Cas6D(replace(cpu, detector=replace(cpu.detector, adapter=False, colour=False)),
                pretrained=False)
    path = _save_as_before(old, tmp_path / "old.pt", "detector", ("adapter", "colour"))
    loaded = Cas6D.load(path)[0]
    assert loaded.detector.adapter is None and not loaded.cfg.detector.colour

    new = Cas6D(cpu, pretrained=False)
    assert new.detector.adapter is not None and new.cfg.detector.colour
    assert ", 1 widened, 0 skipped" in warm_start(new, str(path))  # the head's first conv
    rng = np.random.default_rng(0)
    q = torch.tensor(rng.normal(size=(1, 64, 30, 40)), dtype=torch.float32)
    s = torch.tensor(rng.normal(size=(16, 64, 16, 16)), dtype=torch.float32)
    colour = torch.tensor(rng.uniform(-1, 1, (1, 1, 30, 40)), dtype=torch.float32)
    with torch.no_grad():
        a, b = old.eval().detector(q, s), new.eval().detector(q, s, colour)
        for x, y in zip(a, b, strict=True):
            torch.testing.assert_close(x, y)
        # once trained, both new inputs change the outputs
        new.detector.head[0].weight[:, -1].normal_(0, 0.1)
        with_colour = new.detector(q, s, colour)[0]
        assert not torch.allclose(with_colour, a[0])
        assert not torch.allclose(new.detector(q, s, -colour)[0], with_colour)
        new.detector.adapter[-1].weight.normal_(0, 0.1)
        assert not torch.allclose(new.detector(q, s, colour)[0], with_colour)


def test_frozen_support_features_are_cached_per_group():
    """With the feature network frozen, a group's support f8 are computed once and reused by
    later batches of that group; the cached values equal a fresh computation."""
    from model_export.nets import Cas6D
    from model_export.nets.config import PROFILES
    from model_export.train.data import ModuleStream, collate
    from model_export.train.objectives import _group_features

    torch.manual_seed(3)
    model = Cas6D(PROFILES["cpu"], pretrained=False)
    stream = ModuleStream("detector", 0)
    batch = collate([stream.sample(i) for i in (0, 1)])  # one group
    fresh = _group_features(model, batch, (batch["supports"].shape[1],))
    assert fresh.requires_grad and "_frozen_support_f8" not in model.__dict__
    for p in model.features.parameters():
        p.requires_grad_(False)
    first = _group_features(model, batch, (batch["supports"].shape[1],))
    again = _group_features(model, collate([stream.sample(i) for i in (2, 3)]),
                            (batch["supports"].shape[1],))
    assert len(model.__dict__["_frozen_support_f8"]) == 1
    assert again is not None and torch.equal(first, again)
    torch.testing.assert_close(first, fresh.detach())


def test_detector_batches_carry_the_runtime_colour_map():
    """Training feeds the detector the colour map the service computes: the object colour
    model of the group's support photos (`service.colour`), averaged per stride-8 cell of
    the resized query; the target's cell scores above the image's mean."""
    from model_export.train.data import ModuleStream
    from service.colour import colour_map, colour_model

    stream = ModuleStream("detector", 0)
    a = stream.sample(0)
    sup = stream.gen.group(0).support
    expected = colour_map(colour_model(sup.images, sup.K, sup.poses, neutral=True), a["image"])
    assert a["colour"].shape == (1, *expected.shape) == (1, 32, 32)
    np.testing.assert_array_equal(a["colour"][0], expected)
    j, k = (a["center"] // 8).astype(int)
    assert expected[k, j] > expected.mean()
