"""`dawn-model visualize`: planned modes and the recorded future on the front view and in BEV, the
chosen protocol's headline metric against the number of interactive rounds, and a Rerun recording of
every round's modes and scores."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from dawn_data.drawing import (
    DRIVABLE,
    EGO_LENGTH,
    EGO_WIDTH,
    GROUND_TRUTH,
    MODE_COLOURS,
    AnchorScene,
    bev_panel,
    box_corners,
    contact_sheet,
    draw_path_on_image,
    label,
    write_png,
)
from dawn_data.staging import atomic_path
from dawn_model.dawn import DAWN
from dawn_model.evaluate import EvalWindows, Plans

UPSCALE_TO = 512  # front views narrower than this are enlarged so the drawn paths stay legible


def scene_for_drawing(data: EvalWindows, i: int) -> AnchorScene:
    """Map, agent boxes and past path of window i, already in its anchor frame."""
    s = data.scenes[i]
    drivable = [
        np.asarray(g.exterior.coords)[:, :2] for p in s.drivable_area for g in getattr(p, "geoms", [p])
    ]
    agents = [box_corners(x, y, yaw, length, width) for x, y, yaw, length, width, *_ in s.agents[0].box]
    return AnchorScene(drivable=drivable, agents=agents, past=s.history)


def window_panel(data: EvalWindows, plans: Plans, i: int, image: np.ndarray) -> np.ndarray:
    """Front view (modes by rank, the top mode thickest; recorded future in green) + BEV beside it."""
    log_id = data.windows["log_id"][i]
    K, sensor2ego = data.dataset.camera(log_id)
    scale = max(1, UPSCALE_TO // image.shape[1])
    front = cv2.resize(
        image, (image.shape[1] * scale, image.shape[0] * scale), interpolation=cv2.INTER_LINEAR
    )
    K = np.diag([scale, scale, 1.0]) @ K
    order = np.argsort(-plans.scores[i])
    gt = data.scenes[i].future[: plans.modes.shape[2]]
    paths = []
    for m in order[::-1]:  # lowest score first, so the top mode is drawn last
        colour = MODE_COLOURS[m % len(MODE_COLOURS)]
        thick = 3 if m == order[0] else 1
        draw_path_on_image(front, plans.modes[i, m], K, sensor2ego, colour, thick)
        paths.append((plans.modes[i, m], colour, thick))
    draw_path_on_image(front, gt, K, sensor2ego, GROUND_TRUTH, 2)
    paths.append((gt, GROUND_TRUTH, 2))
    s = data.scenes[i]
    label(
        front, f"{s.window_id}  top mode p={plans.scores[i, order[0]]:.2f}  v={np.hypot(*s.velocity):.1f} m/s"
    )
    bev = bev_panel(scene_for_drawing(data, i), paths, front.shape[0])
    return np.concatenate([front, bev], axis=1)


def write_window_panels(data: EvalWindows, plans: Plans, out: Path, count: int = 8) -> list[Path]:
    """One PNG per selected window plus a contact sheet of all of them; returns the paths."""
    from dawn_data.reader_pool import ReaderPool, read_frames

    picks = np.unique(np.linspace(0, len(data) - 1, min(count, len(data))).round().astype(int))
    cams = dict(zip(data.dataset.logs["log_id"].to_list(), data.dataset.logs["camera"].to_list()))
    pool = ReaderPool()
    written, tiles = [], []
    try:
        for i in picks:
            log, anchor = data.windows["log_id"][int(i)], int(data.windows["anchor_frame"][int(i)])
            image = read_frames(
                pool, data.dataset.root / "videos" / cams[log] / f"{log}.mp4", anchor, anchor
            )[0]
            panel = window_panel(data, plans, int(i), image)
            path = out / f"window-{data.scenes[int(i)].window_id.replace('/', '-')}.png"
            write_png(path, panel)
            written.append(path)
            tiles.append(panel)
    finally:
        pool.close()
    sheet = out / "windows.png"
    write_png(sheet, contact_sheet(tiles, 1 if len(tiles) < 4 else 2))
    return [sheet, *written]


def plot_metric_vs_rounds(rows: dict[str, dict[str, float]], metric: str, path: Path, title: str) -> Path:
    """Line plot of `metric` for each round count (rows keyed by K as text)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ks = sorted(int(k) for k in rows)
    values = [rows[str(k)][metric] for k in ks]
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    ax.plot(ks, values, marker="o")
    ax.set_xlabel("interactive rounds K (0 = proposal only)")
    ax.set_ylabel(metric)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    try:
        with atomic_path(path, keep_suffix=True) as tmp:
            fig.savefig(tmp)
    finally:
        plt.close(fig)
    return path


@torch.no_grad()
def write_rounds_rrd(
    data: EvalWindows, model: DAWN, z: torch.Tensor, c: torch.Tensor, out: Path, seed: int = 0, **options
) -> Path:
    """A Rerun recording of planning on each window, in its anchor frame (x forward, y left).

    Timeline `window` (0, 1, ... over the windows drawn; `window` holds each one's id). Per window:
    world/rounds/K (the M modes of hypothesis a_K, for every round K = 0 (proposal) ... rounds) with
    scores/round_K (that round's mode probabilities), world/plan (the decoded modes, the top one
    widest) with scores/plan, world/recorded_future, world/history, world/agents, world/drivable_area,
    world/ego/camera (the anchor frame's image, drawn under the paths), and metrics/final_l2/...
    (distance of each round's top mode to the recorded future at its last pose, metres).
    """
    from dawn_data import rrd
    from dawn_data.reader_pool import ReaderPool, read_frames

    rr = rrd.require_rerun()
    # Batches and noise as plan_windows draws them, so the plan matches the pictures of the same seed.
    gen, batch = torch.Generator(device=model.device).manual_seed(seed), 32
    results = [
        model.interact(z[i : i + batch], c[i : i + batch], generator=gen, **options)
        for i in range(0, len(z), batch)
    ]
    rounds = [
        torch.cat([r.hypotheses[k] for r in results]).cpu().numpy() for k in range(len(results[0].hypotheses))
    ]
    round_scores = [
        torch.cat([r.hypothesis_scores[k] for r in results]).cpu().numpy() for k in range(len(rounds))
    ]
    modes = torch.cat([r.modes for r in results]).cpu().numpy()
    scores = torch.cat([r.scores for r in results]).cpu().numpy()
    cams = dict(zip(data.dataset.logs["log_id"].to_list(), data.dataset.logs["camera"].to_list()))
    horizon = modes.shape[2]
    pool = ReaderPool()
    try:
        with rrd.recording(
            out, "dawn-model visualize", f"rounds-{seed}", blueprint=_rounds_layout(len(rounds))
        ) as rec:
            rec.log("world/ego/box", rrd.ego_box(EGO_LENGTH, EGO_WIDTH), static=True)
            for i, s in enumerate(data.scenes):
                rec.set_time("window", sequence=i)
                log, anchor = s.log_id, s.anchor_frame
                gt = s.future[:horizon]
                image = read_frames(
                    pool, data.dataset.root / "videos" / cams[log] / f"{log}.mp4", anchor, anchor
                )[0]
                K, sensor2ego = data.dataset.camera(log)
                rrd.log_camera(
                    rec, "world/ego/camera", K, sensor2ego, image.shape[1], image.shape[0], static=False
                )
                jpeg = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))[1].tobytes()
                rec.log("world/ego/camera", rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
                rec.log("world/recorded_future", _strips([gt], [GROUND_TRUTH], ["recorded"], 0.12))
                rec.log(
                    "world/history", _strips([s.history], [(160, 160, 160)], ["history"], 0.06, start=False)
                )
                boxes = s.agents[0]
                rec.log("world/agents", _scene_boxes(boxes))
                rings = [
                    np.asarray(g.exterior.coords)[:, :2]
                    for p in s.drivable_area
                    for g in getattr(p, "geoms", [p])
                ]
                rec.log("world/drivable_area", rr.LineStrips3D(rrd.ground_strips(rings), colors=[DRIVABLE]))
                lines = [f"{s.window_id}  command {s.command}  speed {np.hypot(*s.velocity):.1f} m/s"]
                for k, (traj, p) in enumerate(zip(rounds, round_scores)):
                    name = f"round_{k}"
                    rec.log(f"world/rounds/{k}", _mode_strips(traj[i], p[i], f"a_{k}"))
                    rec.log(f"scores/{name}", rr.BarChart(p[i]))
                    err = float(np.hypot(*(traj[i, p[i].argmax(), -1, :2] - gt[-1, :2])))
                    rec.log(f"metrics/final_l2/{name}", rr.Scalars(err))
                    lines.append(f"a_{k}: top mode {p[i].argmax()} p={p[i].max():.2f}, final L2 {err:.2f} m")
                rec.log("world/plan", _mode_strips(modes[i], scores[i], "plan"))
                rec.log("scores/plan", rr.BarChart(scores[i]))
                err = float(np.hypot(*(modes[i, scores[i].argmax(), -1, :2] - gt[-1, :2])))
                rec.log("metrics/final_l2/plan", rr.Scalars(err))
                lines.append(
                    f"plan: top mode {scores[i].argmax()} p={scores[i].max():.2f}, final L2 {err:.2f} m"
                )
                rec.log("window", rr.TextDocument("\n".join(lines)))
    finally:
        pool.close()
    return Path(out)


def _strips(paths: list[np.ndarray], colours: list, labels: list[str], radius: float, start: bool = True):
    """Ground paths (N, >=2) as LineStrips3D, each starting at the ego (origin) unless start=False."""
    import rerun as rr

    from dawn_data import rrd

    rings = [np.r_[[[0.0, 0.0]], p[:, :2]] if start else p[:, :2] for p in paths]
    return rr.LineStrips3D(rrd.ground_strips(rings, z=0.05), colors=colours, labels=labels, radii=radius)


def _mode_strips(traj: np.ndarray, probs: np.ndarray, prefix: str):
    """(M, H, 3) modes + (M,) probabilities -> one strip per mode, the top mode widest."""
    import rerun as rr

    from dawn_data import rrd

    top = int(probs.argmax())
    return rr.LineStrips3D(
        rrd.ground_strips([np.r_[[[0.0, 0.0]], m[:, :2]] for m in traj], z=0.1),
        colors=[MODE_COLOURS[m % len(MODE_COLOURS)] for m in range(len(traj))],
        labels=[f"{prefix} mode {m} p={p:.2f}" for m, p in enumerate(probs)],
        radii=[0.15 if m == top else 0.05 for m in range(len(traj))],
        show_labels=False,  # shown on hover: six labels per round would hide the paths
    )


def _scene_boxes(boxes):
    """Anchor-frame Boxes (x, y, yaw, length, width, ...) as Boxes3D on the ground."""
    import rerun as rr

    from dawn_data import rrd

    b = boxes.box
    height = 1.6  # the scene boxes carry footprints only
    return rr.Boxes3D(
        centers=np.c_[b[:, :2], np.full(len(b), height / 2)],
        half_sizes=np.c_[b[:, 3:5] / 2, np.full(len(b), height / 2)],
        rotation_axis_angles=[rrd.yaw_rotation(y) for y in b[:, 2]],
        colors=[rrd.track_colour(t) for t in boxes.track_id],
        labels=list(boxes.category),
        show_labels=False,
    )


def _rounds_layout(rounds: int):
    """The viewer's default layout: the anchor-frame world beside the camera with the paths drawn into
    it, every round's scores, the final-pose errors, and the window's summary."""
    import rerun.blueprint as rrb

    from dawn_data import rrd

    overlays = ("/world/rounds/**", "/world/plan", "/world/recorded_future", "/world/agents")
    scores = [rrb.BarChartView(origin=f"/scores/round_{k}", name=f"scores a_{k}") for k in range(rounds)]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="/world", name="world (anchor frame)"),
                rrb.TextDocumentView(origin="/window", name="window"),
                row_shares=[4, 1],
            ),
            rrb.Vertical(
                rrd.camera_view("/world/ego/camera", *overlays),
                rrb.Horizontal(*scores, rrb.BarChartView(origin="/scores/plan", name="scores plan")),
                rrb.TimeSeriesView(origin="/metrics", name="final-pose L2 (m)"),
            ),
        ),
        collapse_panels=True,
    )
