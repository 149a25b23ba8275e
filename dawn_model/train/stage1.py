"""Stage 1: V-JEPA 2 video pretraining of the student encoder on the unified videos.

Per step: the context clips of a batch of windows are read from MP4 (``WindowDataset``'s ``clip`` field:
the window's frames up to its anchor); two multi-block mask generators split each clip's token grid into
context and target; the student encodes only the context tokens, the mask-token predictor fills in the
targets, and the loss is the L1 distance to the EMA teacher's layer-normed features of the full clip at the
target positions, averaged over the generators. The teacher follows the student by EMA after every step.

Masks are drawn for the global batch from (seed, step) and each rank takes its rows, so a DDP run sees
the masks a single process with the same global batch would.

``[stage1] pixel_weight`` > 0 adds a pixel term to the objective (not in the seed, off by default): the
student also encodes the whole clip and a small decoder (``PixelDecoder``) rebuilds every token's tubelet
from it, per-token normalised as MAE's targets are, weighted by ``pixel_weight`` in the total. It gives a
from-scratch encoder a reason to keep what the masked-feature objective lets it drop: detail that no other
part of the clip predicts (a lamp's colour), which a pretrained V-JEPA 2 start brings from large-scale
data.

``init_encoder`` starts from pretrained V-JEPA 2 weights (``dawn_model.train.pretrained``): the student
from them, and the EMA teacher from them too (from ``target_encoder`` of an official checkpoint), so the
first step's targets are the pretrained model's features.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dawn_data.dataset import Dataset
from dawn_data.errors import DawnDataError
from dawn_data.window_dataset import WindowDataset, collate
from dawn_model.config import ModelConfig, PipelineConfig
from dawn_model.ema import ema_update
from dawn_model.modules.encoder import VJEPA2Encoder
from dawn_model.modules.layers import MLP
from dawn_model.train.distributed import DistEnv
from dawn_model.train.jepa_predictor import JepaPredictor, predictor_config_for
from dawn_model.train.lineage import Parent, build_model, freeze_all_but, prefixed, teacher_from, unprefixed
from dawn_model.train.loop import Task
from dawn_model.train.masks import VJEPA2_MASKS, BlockMaskSpec, multiblock_masks, step_rng
from dawn_model.train.pretrained import read_pretrained
from dawn_model.train.video_data import clip_tensor
from dawn_model.weights import load_encoder_weights

MASK_STREAM = 1


def tubelet_pixels(video: Tensor, tubelet: int, patch: int) -> Tensor:
    """video (B, 3, T, H, W) -> each token's pixels (B, N, 3 * tubelet * patch^2), in the encoder's
    row-major (t, h, w) token order, normalised per token (zero mean, unit variance) as MAE's targets."""
    b, c, t, h, w = video.shape
    x = video.reshape(b, c, t // tubelet, tubelet, h // patch, patch, w // patch, patch)
    x = x.permute(0, 2, 4, 6, 1, 3, 5, 7).reshape(b, (t // tubelet) * (h // patch) * (w // patch), -1)
    mean, var = x.mean(dim=-1, keepdim=True), x.var(dim=-1, keepdim=True)
    return (x - mean) / (var + 1e-6) ** 0.5


class PixelDecoder(nn.Module):
    """Student tokens of the whole clip (B, N, enc_dim) -> each token's tubelet pixels (B, N, pixels)."""

    def __init__(self, encoder_dim: int, pixels: int) -> None:
        super().__init__()
        self.mlp = MLP(encoder_dim, 4 * encoder_dim, pixels)

    def forward(self, tokens: Tensor) -> Tensor:
        return self.mlp(tokens)


class JepaObjective(nn.Module):
    """Student encoder + mask-token predictor (+ the pixel decoder); forward returns the stage-1 losses."""

    def __init__(
        self,
        encoder: VJEPA2Encoder,
        predictor: JepaPredictor,
        pixel_decoder: PixelDecoder | None = None,
        pixel_weight: float = 0.0,
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.predictor = predictor
        self.pixel_decoder = pixel_decoder
        self.pixel_weight = pixel_weight

    def forward(
        self,
        video: Tensor,
        contexts: list[Tensor],
        targets: list[Tensor],
        teacher_features: list[Tensor],
    ) -> dict[str, Tensor]:
        """video (B, 3, T, H, W); per mask generator: context ids (B, Kc), target ids (B, Kt) and the
        teacher's normalised features at the targets (B, Kt, D)."""
        grid = self.encoder.grid_of(video.shape)
        out: dict[str, Tensor] = {}
        losses = []
        for m, (ctx_ids, tgt_ids, feats) in enumerate(zip(contexts, targets, teacher_features)):
            ctx = self.encoder(video, masks=ctx_ids)  # (B, Kc, D)
            pred = self.predictor(ctx, ctx_ids, tgt_ids, grid, mask_index=m)  # (B, Kt, D)
            loss = (pred.float() - feats.float()).abs().mean()
            out[f"jepa_mask{m}"] = loss
            losses.append(loss)
        out["jepa"] = torch.stack(losses).mean()
        out["total"] = out["jepa"]
        if self.pixel_decoder is not None:
            cfg = self.encoder.cfg
            target = tubelet_pixels(video, cfg.tubelet_size, cfg.patch_size)  # (B, N, pixels)
            rec = self.pixel_decoder(self.encoder(video))  # (B, N, pixels)
            out["pixel"] = (rec.float() - target.float()).pow(2).mean()
            out["total"] = out["total"] + self.pixel_weight * out["pixel"]
        return out


class Stage1Task(Task):
    stage = 1

    @staticmethod
    def trains(cfg: ModelConfig) -> tuple[str, ...]:
        return ("encoder",)

    def __init__(
        self,
        pipeline: PipelineConfig,
        data: str | Path | None = None,
        cache: str | Path | None = None,
        init: str | Path | None = None,
        init_encoder: str | Path | None = None,
        split: str | None = "train",
        num_workers: int = 2,
        mask_specs: tuple[BlockMaskSpec, ...] = VJEPA2_MASKS,
        stride: int | None = None,
    ) -> None:
        if data is None:
            raise DawnDataError(None, "stage 1 pretrains on video: pass --data DATASET")
        if cache is not None:
            raise DawnDataError(cache, "stage 1 reads video, not a latent cache")
        if init is not None and init_encoder is not None:
            raise DawnDataError(
                init_encoder, "give --init (a DAWN checkpoint) or --init-encoder (V-JEPA 2 weights), not both"
            )
        cfg = pipeline.stage1
        self.dataset_root = Path(data)
        self.dataset = WindowDataset(
            data, pipeline.data.history, pipeline.data.future, stride=stride, split=split, fields=["clip"]
        )
        self.windows = self.dataset.windows
        self.stride = self.dataset.stride
        self.model = build_model(pipeline, cfg.seed)
        self.parent = Parent(init)
        self.parent.load_into(self.model)
        enc = self.model.encoder
        self.pretrained: dict[str, Any] | None = None
        teacher_weights = self.parent.teacher_part("encoder")
        if init_encoder is not None:
            weights = read_pretrained(init_encoder, pipeline.model.encoder)
            load_encoder_weights(enc, weights.student, init_encoder)
            teacher_weights, self.pretrained = weights.teacher, weights.source
        self.teacher = teacher_from(enc, teacher_weights, self.parent.path or init_encoder, "encoder")
        # a parent's teacher resampler (if any) is kept as it is, so later stages find it
        self.carried_teacher = {k: v for k, v in self.parent.teacher.items() if not k.startswith("encoder.")}
        torch.manual_seed(cfg.seed + 1)
        self.predictor = JepaPredictor(
            predictor_config_for(pipeline.model.encoder, len(mask_specs)), enc.cfg.dim
        )
        self.mask_specs = mask_specs
        self.pixel_decoder = None
        if cfg.pixel_weight > 0:
            e = enc.cfg
            self.pixel_decoder = PixelDecoder(e.dim, 3 * e.tubelet_size * e.patch_size**2)
        freeze_all_but(self.model, [enc])
        self.train_module = JepaObjective(enc, self.predictor, self.pixel_decoder, cfg.pixel_weight)
        self.collate = collate
        self.num_workers = num_workers
        self.find_unused_parameters = False

    def to(self, device: torch.device) -> None:
        self.model.to(device)
        self.teacher.to(device)
        self.predictor.to(device)
        if self.pixel_decoder is not None:
            self.pixel_decoder.to(device)

    def inputs(self, batch: Any, step: int, env: DistEnv, seed: int) -> dict[str, Any]:
        video = clip_tensor(batch["clip"], env.device)  # (B, 3, T, H, W)
        grid = self.model.encoder.grid_of(video.shape)
        b = video.shape[0]
        rng = step_rng(seed, step, MASK_STREAM)
        sets = [
            s.rows(env.rank, env.world_size)
            for s in multiblock_masks(self.mask_specs, grid, b * env.world_size, rng)
        ]
        contexts = [torch.from_numpy(s.context).to(env.device) for s in sets]
        targets = [torch.from_numpy(s.target).to(env.device) for s in sets]
        with torch.no_grad():
            h = self.teacher(video).float()  # (B, N, D)
            h = F.layer_norm(h, (h.shape[-1],))
            feats = [torch.gather(h, 1, t.unsqueeze(-1).expand(-1, -1, h.shape[-1])) for t in targets]
        return {"video": video, "contexts": contexts, "targets": targets, "teacher_features": feats}

    def after_step(self, step: int, momentum: float) -> None:
        ema_update(self.teacher, self.model.encoder, momentum)

    def teacher_state(self) -> dict[str, Tensor]:
        return {**self.carried_teacher, **prefixed("encoder", self.teacher)}

    def extra_state(self) -> dict[str, Tensor]:
        extra = prefixed("jepa_predictor", self.predictor)
        if self.pixel_decoder is not None:
            extra.update(prefixed("pixel_decoder", self.pixel_decoder))
        return extra

    def load_state(self, teacher: dict[str, Tensor], extra: dict[str, Tensor]) -> None:
        self.teacher.load_state_dict(unprefixed("encoder", teacher))
        self.carried_teacher = {k: v for k, v in teacher.items() if not k.startswith("encoder.")}
        self.predictor.load_state_dict(unprefixed("jepa_predictor", extra))
        if self.pixel_decoder is not None:
            self.pixel_decoder.load_state_dict(unprefixed("pixel_decoder", extra))

    def describe(self) -> dict[str, Any]:
        from dawn_data.latent_cache import dataset_fingerprint

        ds = Dataset(self.dataset_root)
        return {
            "data": {
                "path": str(self.dataset_root.resolve()),
                "fingerprint": dataset_fingerprint(ds, self.windows_name),
                "windows": self.windows.height,
            },
            "parent": self.parent.record(),
            "pretrained": self.pretrained,
            "jepa_predictor": vars(self.predictor.cfg),
            "pixel_weight": self.train_module.pixel_weight,
        }

    @property
    def windows_name(self) -> str:
        from dawn_data.dataset import windows_filename

        return windows_filename(
            self.model.cfg.encoder.frames, self.model.cfg.predictor.target_frames, self.stride
        )
