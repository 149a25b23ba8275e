"""Every parameter that inference uses is trained: it receives a gradient in a stage that optimises it.

Per trained variant (the seed's ablation rows among them), inference is run with gradients on: the
parameters (per row of the first dimension, so that each query of a table of queries counts on its own)
that the planned trajectories and scores depend on are "used". Each stage's objective is then run on the
same inputs with the stage's own choice of trained modules (``Task.trains``, found through the stage
registry); a used row must receive a gradient in at least one of them. Weights are perturbed first, so
that zero-initialised gates are open and an unused path is not hidden behind a closed one.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator

import numpy as np
import pytest
import torch
from torch import nn

from dawn_model.dawn import DAWN
from dawn_model.train.jepa_predictor import JepaPredictor, predictor_config_for
from dawn_model.train.masks import VJEPA2_MASKS, multiblock_masks
from dawn_model.train.stage1 import JepaObjective
from dawn_model.train.stage2 import ResamplerObjective
from dawn_model.train.stage3 import WorldObjective
from dawn_model.train.stage4 import JointObjective
from dawn_model.train.stages import STAGES
from tests.fixtures.model_support import inputs, one_torch_thread, tiny_model

VARIANTS = {
    "DAWN (K = R)": {"interaction": {"rounds": 2, "train_rounds": 2}},
    "K beyond the trained rounds": {"interaction": {"rounds": 4, "train_rounds": 2}},
    "one-step hypotheses, best-mode rollout": {
        "interaction": {"train_hypotheses": "one_step", "rollout_modes": "best"}
    },
    "anchors, refinement from the hypothesis": {
        "denoiser": {"anchors": True, "refine_start": "hypothesis"},
        "diffusion": {"truncation": 0.2},
    },
    "proposal only": {"interaction": {"rounds": 0, "train_rounds": 0}},
    "backbone only": {"resampler": {"enabled": False}, "interaction": {"rounds": 0, "train_rounds": 0}},
    "one rollout then one plan": {"interaction": {"interactive": False, "rounds": 1, "train_rounds": 1}},
    "w/o world -> action": {"interaction": {"world_to_action": False}},
    "w/o action -> world": {"interaction": {"action_to_world": False}},
    "no aux planner": {"resampler": {"aux_planner": False}},
}


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    with one_torch_thread():
        yield


def _rows(model: nn.Module, relative: float = 0.0) -> dict[str, torch.Tensor]:
    """Per parameter, which rows (first dimension) got a gradient above ``relative`` times the largest
    gradient anywhere: (rows,) bool. A small ``relative`` ignores rounding noise where the exact gradient
    is zero (attention key biases: softmax does not see a shift shared by all keys)."""
    grads = {
        n: (torch.zeros_like(p) if p.grad is None else p.grad).abs() for n, p in model.named_parameters()
    }
    top = max(float(g.max()) for g in grads.values() if g.numel())
    out = {}
    for name, g in grads.items():
        rows = g.reshape(g.shape[0], -1).amax(1) if g.ndim else g.reshape(1)
        out[name] = rows > relative * top
    return out


def _batch(model: DAWN, seed: int = 3) -> dict[str, torch.Tensor]:
    x = inputs(model, batch=4, seed=seed)
    x["command"] = torch.arange(4) % model.cfg.conditioning.commands  # every command row is read
    if not model.cfg.resampler.enabled:
        x["z_target"] = None
    return x


def inference_rows(model: DAWN, x: dict) -> dict[str, torch.Tensor]:
    model = copy.deepcopy(model).eval()
    model.zero_grad(set_to_none=True)
    with torch.enable_grad():
        z = model.encode(x["video"])
        c = model.conditioning(x["ego_status"], x["command"])
        out = model.interact(z, c, generator=torch.Generator().manual_seed(0))
        g = torch.Generator().manual_seed(1)
        weights = torch.randn(out.modes.shape, generator=g), torch.randn(out.scores.shape, generator=g)
        (out.modes * weights[0]).sum().add((out.scores * weights[1]).sum()).backward()
    return _rows(model, relative=1e-6)


def _stage_loss(number: int, m: DAWN, x: dict, seed: int) -> torch.Tensor:
    cfg, gen = m.cfg, torch.Generator().manual_seed(seed)
    dense = m.encoder(x["video"]).detach()
    z = dense if m.resampler is None else m.resampler(dense).detach()
    if number == 1:
        jepa = JepaPredictor(predictor_config_for(cfg.encoder, len(VJEPA2_MASKS)), cfg.encoder.dim)
        grid = m.encoder.grid_of(x["video"].shape)
        sets = multiblock_masks(VJEPA2_MASKS, grid, x["video"].shape[0], np.random.default_rng(seed))
        ctx = [torch.from_numpy(s.context) for s in sets]
        tgt = [torch.from_numpy(s.target) for s in sets]
        feats = [torch.randn(t.shape[0], t.shape[1], cfg.encoder.dim, generator=gen) for t in tgt]
        return JepaObjective(m.encoder, jepa)(x["video"], ctx, tgt, feats)["total"]
    if number == 2:
        objective = ResamplerObjective(m)
        return objective(dense, x["ego_status"], x["command"], x["trajectory"], generator=gen)["total"]
    if number == 3:
        return WorldObjective(m)(z, x["ego_status"], x["command"], x["z_target"])["total"]
    objective = JointObjective(m)
    return objective(z, x["ego_status"], x["command"], x["trajectory"], x["z_target"], generator=gen)["total"]


def training_rows(model: DAWN, steps: int = 3) -> dict[str, torch.Tensor]:
    """Rows of DAWN's parameters that some stage's objective trains (a gradient within ``steps`` steps on
    different batches, and the parameter in the modules the stage optimises). Several steps, because an
    L1 term's gradient on a shared bias is a sum of signs, which can cancel exactly on one batch."""
    cfg = model.cfg
    trained = {name: torch.zeros_like(r) for name, r in _rows(model).items()}
    for number, spec in STAGES.items():
        if number in (2, 3) and not cfg.resampler.enabled:
            continue  # a model without resampler has stages 1 and 4 only
        if number == 3 and model.predictor is None:
            continue  # nothing to train
        m = copy.deepcopy(model).train()
        names = spec.task_class().trains(cfg)
        m.requires_grad_(False)
        for n in names:
            getattr(m, n).requires_grad_(True)
        for seed in range(steps):
            _stage_loss(number, m, _batch(model, seed=10 + seed), seed).backward()
        for name, rows in _rows(m).items():
            if name.split(".")[0] in names:
                trained[name] |= rows
    return trained


def untrained_at_inference(model: DAWN) -> list[str]:
    """Parameter rows inference uses that no stage trains, as "name[rows]"."""
    used, trained = inference_rows(model, _batch(model)), training_rows(model)
    bad = []
    for name, rows in used.items():
        missing = rows & ~trained[name]
        if missing.any():
            bad.append(f"{name}{missing.nonzero().flatten().tolist()}")
    return bad


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_parameter_used_at_inference_is_trained(variant: str) -> None:
    model = tiny_model(**VARIANTS[variant])
    assert untrained_at_inference(model) == []


def test_the_check_catches_a_refinement_query_no_round_trains() -> None:
    """The old layout: more refinement queries than trained rounds, K reaching the untrained ones."""
    model = tiny_model(interaction={"rounds": 4, "train_rounds": 2})
    d = model.denoiser
    with torch.no_grad():
        d.q_ref = nn.Parameter(torch.cat((d.q_ref, torch.randn_like(d.q_ref)), dim=0))  # 4 queries
    assert untrained_at_inference(model) == ["denoiser.q_ref[2, 3]"]


def test_every_trained_module_reaches_the_final_model() -> None:
    """A module a stage trains is inherited (or trained again) by every later stage, up to stage 4."""
    for variant, sections in VARIANTS.items():
        cfg = tiny_model(**sections).cfg
        for number, spec in STAGES.items():
            for module in spec.task_class().trains(cfg):
                for later in range(number + 1, 5):
                    task = STAGES[later].task_class()
                    kept = module in task.trains(cfg) or module in getattr(task, "inherits", ())
                    assert kept, f"{variant}: stage {later} drops the {module} that stage {number} trained"
