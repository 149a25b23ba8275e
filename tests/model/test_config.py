"""Pipeline configuration: the shipped pipelines load with the paper's values; bad files are refused."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from dawn_data.errors import DawnDataError
from dawn_model.config import load_pipeline, model_from_dict, pipeline_from_dict, to_dict
from tests.fixtures import ROOT

PIPELINES = ROOT / "pipelines"


def test_paper_navsim_is_the_paper_configuration() -> None:
    cfg = load_pipeline(PIPELINES / "paper_navsim.toml")
    m = cfg.model
    assert (
        m.encoder.dim,
        m.encoder.depth,
        m.encoder.heads,
        m.encoder.patch_size,
        m.encoder.tubelet_size,
    ) == (
        1024,
        24,
        16,
        16,
        2,
    )
    assert (m.encoder.img_height, m.encoder.img_width, m.encoder.frames) == (256, 512, 4)
    assert m.encoder.num_tokens == 1024  # 2 x 16 x 32
    assert (
        m.resampler.num_latents,
        m.resampler.heads,
        m.resampler.encoder_layers,
        m.resampler.decoder_layers,
    ) == (
        16,
        16,
        4,
        2,
    )
    assert (m.predictor.depth, m.predictor.dim, m.predictor.heads, m.predictor.checkpointing) == (
        12,
        384,
        12,
        True,
    )
    assert (m.denoiser.depth, m.denoiser.dim, m.denoiser.heads, m.denoiser.mlp_ratio) == (12, 384, 12, 4.0)
    assert m.denoiser.modes == 6 and m.diffusion.sample_steps == 5
    assert m.trajectory.poses == 8 and m.trajectory.dt == 0.5
    assert m.interaction.rounds == 4 and m.rollout_steps == 8
    assert (m.loss.velocity, m.loss.yaw) == (0.5, 0.5)
    s = cfg.stage4
    assert (s.epochs, s.lr, s.lr_start, s.warmup_epochs, s.weight_decay, s.ema_start, s.ema_end) == (
        150,
        1e-4,
        5e-5,
        8.0,
        0.04,
        0.996,
        0.999,
    )


def test_paper_nuscenes_has_six_poses() -> None:
    cfg = load_pipeline(PIPELINES / "paper_nuscenes.toml")
    assert cfg.model.trajectory.poses == 6 and cfg.data.poses == 6
    assert cfg.model.encoder.dim == 1024


def test_demo_is_small() -> None:
    cfg = load_pipeline(PIPELINES / "demo.toml")
    assert cfg.model.encoder.dim <= 128 and cfg.model.encoder.depth <= 4
    assert cfg.model.encoder.img_height * cfg.model.encoder.img_width <= 128 * 256
    assert cfg.model.predictor.depth <= 4 and cfg.model.denoiser.depth <= 4


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "p.toml"
    path.write_text(text)
    return path


def test_unknown_key_is_named(tmp_path: Path) -> None:
    path = write(tmp_path, "[model.predictor]\ndepht = 3\n")
    with pytest.raises(DawnDataError) as e:
        load_pipeline(path)
    assert "[model.predictor]" in str(e.value) and "'depht'" in str(e.value)
    assert e.value.path == str(path)


def test_unknown_section_is_named(tmp_path: Path) -> None:
    with pytest.raises(DawnDataError, match="unknown key 'stage5'"):
        load_pipeline(write(tmp_path, "[stage5]\nepochs = 3\n"))


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('[model.denoiser]\ndepth = "twelve"\n', "model.denoiser.depth: expected an integer"),
        ("[model.denoiser]\ndepth = 2.5\n", "model.denoiser.depth: expected an integer"),
        ("[model.predictor]\ncheckpointing = 1\n", "model.predictor.checkpointing: expected true or false"),
        ("[stage2]\nlr = true\n", "stage2.lr: expected a number"),
        ('[model.conditioning]\nego_scale = [1.0, "a", 1, 1, 1]\n', "model.conditioning.ego_scale[1]"),
        ('[model.interaction]\nrollout_modes = "some"\n', "model.interaction.rollout_modes: expected one of"),
        ("[model.resampler]\nnum_latents = 0\n", "num_latents = 0 must be positive"),
        ("[model.encoder]\ndim = 30\nheads = 4\n", "[model.encoder] encoder dim 30 is not a multiple"),
        ('[model.denoiser]\nrefine_start = "prompt"\n', "model.denoiser.refine_start: expected one of"),
        ("[model.diffusion]\ntruncation = 1.5\n", "truncation = 1.5 must lie in (0, 1]"),
        ("[model.diffusion]\ntruncation = 0.002\n", "exceeds the 2 timesteps in use"),
        ("[model.conditioning]\nhistory_poses = 4\n", "history_poses = 4 must be below the 4 context frames"),
        ("[model.conditioning]\nhistory_scale = [1.0, 0.0, 1.0]\n", "history_scale must be three positive"),
        ("[model.interaction]\ninteractive = false\n", "one rollout then one plan: set rounds = 1"),
        ("[model.interaction]\nhorizon_s = 0.0\n", "horizon_s = 0 (no rollout) is the proposal only"),
        ("[model.interaction]\ntrain_rounds = 0\n", "has only its proposal: rounds = 4 must be 0"),
        (
            "[model.resampler]\nenabled = false\n",
            "reads the dense encoder tokens and makes the proposal only",
        ),
        ("[model.denoiser]\nrefine_queries = 6\n", "unknown key 'refine_queries'"),  # one per trained round
    ],
)
def test_wrong_values_are_named(tmp_path: Path, text: str, key: str) -> None:
    with pytest.raises(DawnDataError) as e:
        load_pipeline(write(tmp_path, text))
    assert key in str(e.value)


def test_data_keys_are_inherited_and_must_agree(tmp_path: Path) -> None:
    cfg = load_pipeline(write(tmp_path, "[data]\nwidth = 256\nheight = 128\nposes = 6\n"))
    assert (cfg.model.encoder.img_width, cfg.model.encoder.img_height, cfg.model.trajectory.poses) == (
        256,
        128,
        6,
    )
    with pytest.raises(DawnDataError, match=r"\[model.encoder\] frames = 8 disagrees with \[data\]"):
        load_pipeline(write(tmp_path, "[model.encoder]\nframes = 8\n"))


def test_horizon_must_fit_the_frame_grid(tmp_path: Path) -> None:
    with pytest.raises(DawnDataError, match="not a multiple"):
        load_pipeline(write(tmp_path, "[model.interaction]\nhorizon_s = 1.2\n"))
    with pytest.raises(DawnDataError, match="more than predictor.target_frames"):
        load_pipeline(write(tmp_path, "[data]\nfuture = 8\n[model.interaction]\nhorizon_s = 4.5\n"))


def test_bad_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(DawnDataError, match="not valid TOML"):
        load_pipeline(write(tmp_path, "[data\n"))
    with pytest.raises(DawnDataError, match="does not exist"):
        load_pipeline(tmp_path / "nope.toml")


def test_model_config_round_trips_through_a_dict() -> None:
    cfg = load_pipeline(PIPELINES / "demo.toml").model
    assert model_from_dict(to_dict(cfg)) == cfg


# ----------------------------------------------------------------------------- tags of the paper pipelines
_TAG = re.compile(r"#\s*\[(paper|paper, [^\]]+|not in the paper[^\]]*)\]")


def _tagged_keys(path: Path) -> list[tuple[str, str, str]]:
    """(section, key, tag) of every key line of a pipeline file; a key without a tag fails the test."""
    out, section = [], ""
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if stripped.startswith("["):
            section = stripped.split("]")[0].strip("[")
            continue
        key = stripped.split("=")[0].strip()
        if section == "" and key in ("name", "description"):
            continue
        tag = _TAG.search(line)
        assert tag, f"{path.name}:{n}: key {key} has no [paper] / [paper, ...] / [not in the paper] tag"
        out.append((section, key, tag.group(1)))
    return out


def _value(cfg: object, section: str, key: str) -> object:
    obj = cfg
    for part in section.split("."):
        obj = getattr(obj, part)
    return getattr(obj, key)


@pytest.mark.parametrize("name", ["paper_navsim", "paper_navsim_256", "paper_nuscenes"])
def test_every_value_the_paper_pipeline_takes_from_the_paper_is_the_default(name: str) -> None:
    path = PIPELINES / f"{name}.toml"
    cfg, default = load_pipeline(path), pipeline_from_dict({})
    keys = _tagged_keys(path)
    paper = [(s, k) for s, k, tag in keys if tag == "paper"]
    assert len(paper) >= 40
    for section, key in paper:
        assert _value(cfg, section, key) == _value(default, section, key), f"[{section}] {key}"
    for section, key, tag in keys:  # a setting-specific value of the paper is not the default one
        if tag.startswith("paper, "):
            assert _value(cfg, section, key) != _value(default, section, key), f"[{section}] {key}"


def test_the_paper_states_these_defaults() -> None:
    """Values the seed states, checked against the dataclass defaults directly."""
    m = pipeline_from_dict({}).model
    assert m.interaction.train_hypotheses == "solver"  # a_r = G(...) in the seed's training algorithm
    assert (m.interaction.rounds, m.interaction.horizon_s, m.interaction.interactive) == (4, 4.0, True)
    assert (m.resampler.num_latents, m.resampler.heads, m.resampler.encoder_layers) == (16, 16, 4)
    assert (m.denoiser.modes, m.diffusion.sample_steps, m.loss.velocity, m.loss.yaw) == (6, 5, 0.5, 0.5)


def test_the_256_pipeline_is_the_seed_ablation_resolution() -> None:
    a, b = load_pipeline(PIPELINES / "paper_navsim_256.toml"), load_pipeline(PIPELINES / "paper_navsim.toml")
    assert (a.data.width, a.data.height, a.model.encoder.num_tokens) == (256, 256, 512)  # 2 x 16 x 16
    assert to_dict(a.model.resampler) == to_dict(b.model.resampler)
    assert to_dict(a.model.interaction) == to_dict(b.model.interaction)


def test_the_paper_pipelines_train_mode_scores_with_anchors() -> None:
    for name in ("paper_navsim", "paper_navsim_256", "paper_nuscenes"):
        m = load_pipeline(PIPELINES / f"{name}.toml").model
        assert m.denoiser.anchors and m.diffusion.truncation < 1.0, name
