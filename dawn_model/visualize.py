"""`dawn-model visualize`: planned modes and the recorded future on the front view and in BEV, and
the chosen protocol's headline metric against the number of interactive rounds."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from dawn_data.drawing import (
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
    from dawn_model.train.video_data import ReaderPool, read_frames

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
