"""Pinhole rendering of the synthetic world with OpenCV polygon fills.

Every frame is painted back to front: a per-camera cached background (sky gradient, grass that
fades into haze with distance), the road's ground layers (verge, shoulders, asphalt, edge lines,
dashed centre line) projected through the pinhole model and clipped at the near plane, then
roadside trees and vehicles in painter's order, far to near. Vehicles are shaded 3D boxes (body,
cabin or cargo box, wheels band) with tail lights that turn bright when the vehicle brakes, the
visual cue a model needs to anticipate the ego's braking.

Coordinates: camera axes x right, y down, z forward; pixel (u, v) = K @ (x/z, y/z, 1), with
integer pixel coordinates at pixel centres (OpenCV's convention).
"""

from __future__ import annotations

import hashlib
import math
from functools import lru_cache

import cv2
import numpy as np
import shapely

from dawn_data.records import Camera
from dawn_data.synth.scenarios import CROSSING_WIDTH, LAMP_SIZE, SIGNAL_HEAD, SIGNAL_HEAD_BOTTOM
from dawn_data.synth.world import SynthLog, Track

NEAR = 0.3  # near clipping plane, m
SHIFT = 4  # sub-pixel bits for cv2 polygon vertices
_SCALE = float(1 << SHIFT)
DRAW_AHEAD, DRAW_BEHIND = 220.0, 120.0  # road drawn this far along the road from the camera, m
MARKING_RANGE = 130.0  # lane markings drawn this far along the road from the camera, m
OBJECT_RANGE = 160.0  # vehicles and trees farther than this are left to the haze

SKY_ZENITH = np.array([88.0, 136.0, 204.0])
SKY_HORIZON = np.array([196.0, 212.0, 228.0])
HAZE = np.array([184.0, 194.0, 204.0])
GRASS = np.array([78.0, 116.0, 52.0])
VERGE = (128, 120, 100)
SHOULDER = (112, 112, 114)
ASPHALT = (78, 78, 82)
MARKING = (232, 232, 226)
GLASS = np.array([38.0, 48.0, 60.0])
TAIL_OFF, TAIL_ON = np.array([110.0, 16.0, 18.0]), np.array([255.0, 46.0, 40.0])
HEADLIGHT = np.array([236.0, 232.0, 206.0])
INDICATOR_OFF, INDICATOR_ON = np.array([120.0, 76.0, 20.0]), np.array([255.0, 168.0, 20.0])
SKIN, TROUSERS = np.array([214.0, 170.0, 140.0]), np.array([40.0, 44.0, 70.0])
SIGNAL_LAMPS = {  # lamp -> (off, on) colours; red on top
    "red": (np.array([70.0, 18.0, 16.0]), np.array([255.0, 40.0, 30.0])),
    "amber": (np.array([72.0, 52.0, 12.0]), np.array([255.0, 176.0, 0.0])),
    "green": (np.array([14.0, 60.0, 28.0]), np.array([40.0, 235.0, 90.0])),
}
FOG_START, FOG_DISTANCE = 12.0, 300.0  # haze starts 12 m away, covers 1 - 1/e of a colour 300 m on
SUN = np.array([0.35, -0.25, 0.9]) / np.linalg.norm([0.35, -0.25, 0.9])  # global frame, towards the sun


def _haze(dist: np.ndarray | float) -> np.ndarray:
    """Weight of the haze colour at a distance (m): 0 up to FOG_START, then rising smoothly towards 1."""
    return 1.0 - np.exp(-np.maximum(np.asarray(dist, dtype=np.float64) - FOG_START, 0.0) / FOG_DISTANCE)


def camera(
    width: int,
    height: int,
    hfov_deg: float = 70.0,
    name: str = "CAM_FRONT",
    yaw_deg: float = 0.0,
    pitch_deg: float = 0.0,
    translation: tuple[float, float, float] = (1.0, 0.0, 1.5),
) -> Camera:
    """A pinhole camera on the ego: `yaw_deg` turns it left of forward, `pitch_deg` tilts it down."""
    fx = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    k = np.array([[fx, 0.0, width / 2], [0.0, fx, height / 2], [0.0, 0.0, 1.0]])
    # columns: the camera's x (right), y (down), z (forward) axes in the ego frame, looking forward
    forward_cam = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    cy, sy = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    cp, sp = math.cos(math.radians(pitch_deg)), math.sin(math.radians(pitch_deg))
    yaw = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    pitch = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])  # about ego y: positive looks down
    t = np.eye(4)
    t[:3, :3] = yaw @ pitch @ forward_cam
    t[:3, 3] = translation
    return Camera(name=name, width=int(width), height=int(height), intrinsics=k, sensor2ego=t)


def front_camera(width: int, height: int, hfov_deg: float = 70.0, name: str = "CAM_FRONT") -> Camera:
    """The forward camera: 1.5 m above the ground, 1.0 m ahead of the ego centre, looking forward."""
    return camera(width, height, hfov_deg, name)


# ---------------------------------------------------------------------------------------------
# Per-camera background


@lru_cache(maxsize=16)
def _background_cached(width: int, height: int, k_bytes: bytes, r_bytes: bytes, cam_z: float):
    k = np.frombuffer(k_bytes).reshape(3, 3)
    r = np.frombuffer(r_bytes).reshape(3, 3)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(k).T @ r.T  # (H, W, 3) ego frame
    horiz = np.hypot(rays[..., 0], rays[..., 1])
    elev = rays[..., 2] / np.linalg.norm(rays, axis=-1)
    ground = rays[..., 2] < -1e-9
    dist = np.where(ground, cam_z * horiz / np.maximum(-rays[..., 2], 1e-9), np.inf)
    fog = _haze(dist)  # (H, W) haze weight on the ground, 1 in the sky
    sky_w = np.clip(elev, 0.0, 1.0)[..., None] ** 0.6
    sky = SKY_HORIZON * (1 - sky_w) + SKY_ZENITH * sky_w
    grass = GRASS * (1 - fog[..., None]) + HAZE * fog[..., None]
    # a soft horizon: blend sky and far ground over the last fraction of a degree of elevation
    w_sky = np.clip(elev / 0.004 + 0.5, 0.0, 1.0)[..., None]
    img = np.where(ground[..., None], grass, sky) * (1 - w_sky) + sky * w_sky
    bg = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    # the ground layers are fogged afterwards; only rows that see ground beyond FOG_START need it
    fog_ground = np.where(ground, fog, 0.0).astype(np.float32)
    rows = np.nonzero((fog_ground > 0.5 / 255).any(axis=1))[0]
    r0, r1 = (int(rows[0]), int(rows[-1]) + 1) if len(rows) else (0, 0)
    haze = np.ascontiguousarray(np.broadcast_to(HAZE.astype(np.uint8), (r1 - r0, width, 3)))
    fog_band = np.ascontiguousarray(fog_ground[r0:r1])
    return bg, (1.0 - fog_band, fog_band), r0, r1, haze


def _background(cam: Camera):
    r = np.ascontiguousarray(cam.sensor2ego[:3, :3], dtype=np.float64)
    k = np.ascontiguousarray(cam.intrinsics, dtype=np.float64)
    return _background_cached(cam.width, cam.height, k.tobytes(), r.tobytes(), float(cam.sensor2ego[2, 3]))


# ---------------------------------------------------------------------------------------------
# Projection


class _View:
    """One camera at one ego pose: global points -> camera frame -> pixels."""

    def __init__(self, cam: Camera, ego_x: float, ego_y: float, ego_yaw: float) -> None:
        c, s = math.cos(ego_yaw), math.sin(ego_yaw)
        ego2global = np.array([[c, -s, 0.0, ego_x], [s, c, 0.0, ego_y], [0.0, 0.0, 1.0, 0.0], [0, 0, 0, 1.0]])
        cam2global = ego2global @ np.asarray(cam.sensor2ego, dtype=np.float64)
        self.rot = cam2global[:3, :3].T  # global -> camera
        self.pos = cam2global[:3, 3]
        self.k = np.asarray(cam.intrinsics, dtype=np.float64)
        self.width, self.height = cam.width, cam.height

    def to_cam(self, pts: np.ndarray) -> np.ndarray:
        """(..., 3) global -> (..., 3) camera frame."""
        return (pts - self.pos) @ self.rot.T

    def pixels(self, pc: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points with z >= NEAR -> (..., 2) fixed-point pixel coordinates."""
        k = self.k
        z = pc[..., 2]
        u = k[0, 0] * pc[..., 0] / z + k[0, 1] * pc[..., 1] / z + k[0, 2]
        v = k[1, 1] * pc[..., 1] / z + k[1, 2]
        return np.round(np.stack([u, v], -1) * _SCALE).astype(np.int32)

    def polygon(self, pc: np.ndarray) -> np.ndarray | None:
        """A camera-frame polygon (P, 3), clipped to z >= NEAR, as cv2 fixed-point vertices (Q, 2)."""
        inside = pc[:, 2] >= NEAR
        if inside.all():
            return self.pixels(pc)
        if not inside.any():
            return None
        return self.pixels(_clip_near(pc, inside))


def _clip_near(pc: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman against the one plane z = NEAR, vectorised over the polygon's edges."""
    nxt = np.roll(pc, -1, axis=0)
    nxt_in = np.roll(inside, -1)
    t = (NEAR - pc[:, 2]) / np.where(nxt[:, 2] != pc[:, 2], nxt[:, 2] - pc[:, 2], 1.0)
    cross = pc + t[:, None] * (nxt - pc)
    cross[:, 2] = NEAR
    # each edge emits its start vertex if inside, then the crossing point if it crosses the plane
    cand = np.stack([pc, cross], 1).reshape(-1, 3)
    keep = np.stack([inside, inside != nxt_in], 1).reshape(-1)
    return cand[keep]


def _fog(color: np.ndarray, dist: float) -> tuple[int, int, int]:
    w = float(_haze(dist))
    c = np.asarray(color, dtype=np.float64) * (1 - w) + HAZE * w
    return int(c[0]), int(c[1]), int(c[2])


# ---------------------------------------------------------------------------------------------
# Road surface


def _road_frame(road) -> dict:
    cache = road._cache
    if "render" not in cache:
        h = road.heading
        cache["render"] = {"normal": np.stack([-np.sin(h), np.cos(h)], -1), "dashes": road.center_dashes()}
    return cache["render"]


def _draw_road(img: np.ndarray, view: _View, road, s_cam: float) -> None:
    geo = _road_frame(road)
    k0 = max(0, int((s_cam - DRAW_BEHIND) / road.ds))
    k1 = min(len(road.heading), int((s_cam + DRAW_AHEAD) / road.ds) + 1)
    if k1 - k0 < 2:
        return
    idx = np.arange(k0, k1, 2)
    if idx[-1] != k1 - 1:
        idx = np.append(idx, k1 - 1)
    c, nrm = road.centerline[idx], geo["normal"][idx]
    lw, hw = road.lane_width, road.half_width
    # paint farther than this would only alias into stray bright pixels near the horizon
    paint = np.abs(idx * road.ds - s_cam) <= MARKING_RANGE

    def strip(d0: float, d1: float, sel: np.ndarray | slice = slice(None)) -> np.ndarray | None:
        cc, nn = c[sel], nrm[sel]
        if len(cc) < 2:
            return None
        xy = np.vstack([cc + d0 * nn, (cc + d1 * nn)[::-1]])
        pts = np.concatenate([xy, np.zeros((len(xy), 1))], -1)
        return view.polygon(view.to_cam(pts))

    layers = [
        ((-hw - 0.7, hw + 0.7), VERGE, slice(None)),
        ((-hw, hw), SHOULDER, slice(None)),
        ((-lw, lw), ASPHALT, slice(None)),
        ((lw - 0.16, lw - 0.02), MARKING, paint),
        ((-lw + 0.02, -lw + 0.16), MARKING, paint),
    ]
    for (d0, d1), color, sel in layers:
        poly = strip(d0, d1, sel)
        if poly is not None and len(poly) >= 3:
            line = cv2.LINE_AA if d1 - d0 < 1.0 else cv2.LINE_8
            cv2.fillPoly(img, [poly], color, line, SHIFT)

    dashes = geo["dashes"]
    sel = dashes[(dashes[:, 1] > s_cam - MARKING_RANGE) & (dashes[:, 0] < s_cam + MARKING_RANGE)]
    if len(sel):
        ends = sel.reshape(-1)
        ctr = road.point(ends, 0.0).reshape(-1, 2, 2)
        hd = road.heading_at(ends).reshape(-1, 2)
        n = np.stack([-np.sin(hd), np.cos(hd)], -1) * 0.07
        quads = np.stack(
            [ctr[:, 0] - n[:, 0], ctr[:, 1] - n[:, 1], ctr[:, 1] + n[:, 1], ctr[:, 0] + n[:, 0]], 1
        )
        pc = view.to_cam(np.concatenate([quads, np.zeros((*quads.shape[:2], 1))], -1))  # (D, 4, 3)
        in_front = (pc[..., 2] >= NEAR).all(1)
        polys = list(view.pixels(pc[in_front]))
        for q in pc[~in_front]:
            p = view.polygon(q)
            if p is not None and len(p) >= 3:
                polys.append(p)
        if polys:
            cv2.fillPoly(img, polys, MARKING, cv2.LINE_AA, SHIFT)


def _apply_fog(img: np.ndarray, cam: Camera) -> None:
    """Haze over the ground layers, by each pixel's ground distance (the background carries its own)."""
    _, (keep, fog), r0, r1, haze = _background(cam)
    if r1 > r0:
        img[r0:r1] = cv2.blendLinear(img[r0:r1], haze, keep, fog)


# ---------------------------------------------------------------------------------------------
# Objects: vehicles and roadside trees


# face corner order (indices into a box's 8 corners) and the face's outward local normal;
# corners: bit 0 -> +x, bit 1 -> +y, bit 2 -> +z
_FACES = [
    ((1, 3, 7, 5), (1.0, 0.0, 0.0)),  # front
    ((0, 4, 6, 2), (-1.0, 0.0, 0.0)),  # rear
    ((2, 6, 7, 3), (0.0, 1.0, 0.0)),  # left
    ((0, 1, 5, 4), (0.0, -1.0, 0.0)),  # right
    ((4, 5, 7, 6), (0.0, 0.0, 1.0)),  # top
]


def _box(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> np.ndarray:
    """(8, 3) local corners of an axis-aligned box."""
    return np.array([[(x0, x1)[i & 1], (y0, y1)[(i >> 1) & 1], (z0, z1)[(i >> 2) & 1]] for i in range(8)])


def _panel_x(x: float, y0: float, y1: float, z0: float, z1: float) -> np.ndarray:
    """(4, 3) a rectangle in the plane x = const (front or rear), in the vehicle frame."""
    return np.array([[x, y0, z0], [x, y1, z0], [x, y1, z1], [x, y0, z1]])


def _panel_y(y: float, x0: float, x1: float, z0: float, z1: float) -> np.ndarray:
    """(4, 3) a rectangle in the plane y = const (a side), in the vehicle frame."""
    return np.array([[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z1]])


_FRONT, _REAR = np.array([1.0, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0])


class _VehicleModel:
    """A vehicle's quads in its own frame (x forward, y left, z up, origin on the ground at the box
    centre), built once per vehicle: the body parts plus decals (windows, lights) on their faces."""

    def __init__(
        self,
        category: str,
        length: float,
        width: float,
        height: float,
        color: tuple,
        indicators: bool = False,
    ) -> None:
        lx, wy = length / 2, width / 2
        body = np.asarray(color, dtype=np.float64)
        dark = np.array([26.0, 26.0, 28.0])
        # lit: 0 body, 1 lamp, 2 tail lamp, 3 brake-only lamp, 4 left indicator, 5 right indicator
        quads, normals, colors, lit = [], [], [], []
        pieces: list[list[int]] = []  # indices of each solid piece's faces, in drawing order

        def add(quad: np.ndarray, nrm, col: np.ndarray, kind: int = 0) -> int:
            quads.append(quad)
            normals.append(np.asarray(nrm, dtype=np.float64))
            colors.append(np.asarray(col, dtype=np.float64))
            lit.append(kind)
            return len(quads) - 1

        def box(corners: np.ndarray, cols: dict[int, np.ndarray] | np.ndarray) -> list[int]:
            return [
                add(corners[list(ids)], nrm, cols[f] if isinstance(cols, dict) else cols)
                for f, (ids, nrm) in enumerate(_FACES)
            ]

        def lights(x: float, z0: float, z1: float, kind: int, size: float = 0.32) -> None:
            sign = 1.0 if x > 0 else -1.0
            x = x + sign * 0.01  # just proud of the face, so it is painted over it
            for side in (-1.0, 1.0):
                quad = _panel_x(x, side * (wy - 0.08), side * (wy - 0.08 - size), z0, z1)
                add(quad, sign * _FRONT, HEADLIGHT if kind == 1 else TAIL_OFF, kind)

        clearance = min(0.3, 0.18 * height)
        human = category.startswith("human")
        if human:  # legs
            under = box(_box(-0.35 * lx, 0.35 * lx, -0.7 * wy, 0.7 * wy, 0.0, 0.48 * height), TROUSERS)
        else:  # wheels
            under = box(_box(-lx + 0.35, lx - 0.35, -wy + 0.08, wy - 0.08, 0.0, clearance), dark)
        self.split_x = np.inf  # trucks: the camera ahead of this x sees the cab in front of the cargo box
        if human:  # torso and head
            pieces.append(box(_box(-0.5 * lx, 0.5 * lx, -wy, wy, 0.48 * height, 0.84 * height), body))
            pieces.append(box(_box(-0.4 * lx, 0.4 * lx, -0.35 * wy, 0.35 * wy, 0.86 * height, height), SKIN))
        elif category == "vehicle.car":
            belt = 0.58 * height
            pieces.append(box(_box(-lx, lx, -wy, wy, clearance, belt), body))
            cx0, cx1, cy = -0.32 * length, 0.2 * length, 0.43 * width
            pieces.append(box(_box(cx0, cx1, -cy, cy, belt, height), body * 0.9))
            # windows inset in the cabin's faces, leaving body-coloured pillars and roof edge
            z0, z1 = belt + 0.04, height - 0.07
            add(_panel_x(cx1 + 0.01, -cy + 0.09, cy - 0.09, z0, z1), _FRONT, GLASS)
            add(_panel_x(cx0 - 0.01, cy - 0.09, -cy + 0.09, z0, z1), _REAR, GLASS)
            for side in (-1.0, 1.0):
                window = _panel_y(side * (cy + 0.01), cx0 + 0.12, cx1 - 0.12, z0, z1)
                add(window, (0.0, side, 0.0), GLASS * 1.1)
            lights(-lx, belt - 0.22, belt - 0.06, 2)
            lights(lx, belt - 0.2, belt - 0.08, 1, size=0.28)
            # the high-mounted third brake light
            add(_panel_x(-0.32 * length - 0.01, 0.2, -0.2, height - 0.11, height - 0.06), _REAR, TAIL_ON, 3)
        elif category == "vehicle.truck":
            cab_len = min(2.2, 0.3 * length)
            cargo_col = np.array([218.0, 218.0, 214.0]) if color[0] + color[1] > 250 else body * 0.6 + 90
            pieces.append(box(_box(-lx, lx - cab_len - 0.2, -wy, wy, clearance, height), cargo_col))
            pieces.append(box(_box(lx - cab_len, lx, -wy + 0.05, wy - 0.05, clearance, 0.82 * height), body))
            self.split_x = lx - cab_len - 0.1
            z_ws = 0.82 * height
            add(_panel_x(lx + 0.01, -wy + 0.15, wy - 0.15, z_ws - 0.75, z_ws - 0.1), _FRONT, GLASS)
            lights(-lx, clearance + 0.15, clearance + 0.4, 2, size=0.35)
            lights(lx, clearance + 0.35, clearance + 0.55, 1)
        else:  # bus
            pieces.append(box(_box(-lx, lx, -wy, wy, clearance, height), body))
            z0, z1 = 0.5 * height, 0.86 * height
            for side in (-1.0, 1.0):
                add(_panel_y(side * (wy + 0.01), -lx + 0.4, lx - 0.3, z0, z1), (0.0, side, 0.0), GLASS)
            add(_panel_x(lx + 0.01, -wy + 0.1, wy - 0.1, 0.35 * height, z1), _FRONT, GLASS)
            lights(-lx, clearance + 0.3, clearance + 0.6, 2, size=0.3)
            lights(lx, clearance + 0.3, clearance + 0.5, 1)
        if indicators:  # amber corner lamps beside the tail and head lamps, front and rear
            z0 = (0.58 * height if category == "vehicle.car" else clearance + 0.3) - 0.2
            for x, nrm in ((-lx - 0.015, _REAR), (lx + 0.015, _FRONT)):
                for side, kind in ((1.0, 4), (-1.0, 5)):
                    add(_panel_x(x, side * wy, side * (wy - 0.16), z0, z0 + 0.14), nrm, INDICATOR_OFF, kind)
        decals = list(range(max(max(p) for p in pieces) + 1, len(quads)))
        solid = [under, *pieces]
        self.order_ahead = np.array([i for p in solid for i in p] + decals)  # camera ahead of split_x
        self.order_behind = np.array([i for p in [under, *pieces[::-1]] for i in p] + decals)
        self.quads = np.stack(quads)  # (P, 4, 3)
        self.normals = np.stack(normals)  # (P, 3)
        self.centres = self.quads.mean(1)  # (P, 3)
        self.colors = np.stack(colors)  # (P, 3)
        self.lit = np.array(lit)
        self.footprint = np.array([[lx, wy, 0.0], [-lx, wy, 0.0], [-lx, -wy, 0.0], [lx, -wy, 0.0]])


@lru_cache(maxsize=4096)
def _vehicle_model(
    category: str, length: float, width: float, height: float, color: tuple, indicators: bool = False
) -> _VehicleModel:
    return _VehicleModel(category, length, width, height, color, indicators)


def _draw_vehicle(
    img: np.ndarray, view: _View, tr: Track, state: np.ndarray, braking: bool, blink: bool = False
) -> None:
    indicators = tr.indicator is not None
    model = _vehicle_model(tr.category, tr.length, tr.width, tr.height, tuple(tr.color), indicators)
    x, y, yaw = float(state[0]), float(state[1]), float(state[2])
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    origin = np.array([x, y, 0.0])
    dist = float(np.linalg.norm(origin - view.pos))
    haze = float(_haze(dist))
    # contact shadow: the box's footprint, darker than whatever ground it stands on
    poly = view.polygon(view.to_cam(model.footprint @ rot.T + origin))
    if poly is not None and len(poly) >= 3:
        cv2.fillPoly(img, [poly], _fog(np.array([40.0, 40.0, 42.0]), dist), cv2.LINE_AA, SHIFT)

    cam_local = (view.pos - origin) @ rot  # the camera in the vehicle's frame, for back-face culling
    visible = np.einsum("pj,pj->p", cam_local - model.centres, model.normals) > 0
    visible &= (model.lit != 3) | braking
    shade = np.where(
        model.normals[:, 2] > 0.5, 1.0, 0.62 + 0.38 * np.maximum(0.0, model.normals @ (rot.T @ SUN))
    )
    colors = model.colors.copy()
    if braking:
        colors[model.lit == 2] = TAIL_ON
    if blink:  # hazard: all four indicators; "left": the left ones
        colors[(model.lit == 4) | ((model.lit == 5) & (tr.indicator == "hazard"))] = INDICATOR_ON
    shade[model.lit > 0] = 1.0
    colors = colors * shade[:, None] * (1 - haze) + HAZE * haze
    colors = colors.astype(np.int32).tolist()
    pc = view.to_cam(model.quads @ rot.T + origin)  # (P, 4, 3)
    in_front = (pc[..., 2] >= NEAR).all(1)
    px = view.pixels(np.where(in_front[:, None, None], pc, 1.0))
    order = model.order_ahead if cam_local[0] > model.split_x else model.order_behind
    for p in order:
        if not visible[p]:
            continue
        poly = px[p] if in_front[p] else view.polygon(pc[p])
        if poly is not None and len(poly) >= 3:
            cv2.fillPoly(img, [poly], colors[p], cv2.LINE_AA, SHIFT)


def _scenery(road) -> np.ndarray:
    """(T, 6) roadside trees: x, y, trunk height, canopy radius, colour jitter, side. Fixed per road."""
    cache = road._cache
    if "trees" not in cache:
        digest = hashlib.sha1(np.ascontiguousarray(road.centerline[:2]).tobytes()).digest()
        rng = np.random.default_rng(int.from_bytes(digest[:8], "little"))
        rows = []
        for side in (-1.0, 1.0):
            density = rng.uniform(0.02, 0.12)  # trees per metre of road
            s = rng.uniform(0, 10)
            while s < road.length:
                d = side * (road.half_width + 2.5 + rng.exponential(8.0))
                xy = road.point(s, d)
                rows.append(
                    (xy[0], xy[1], rng.uniform(1.5, 3.5), rng.uniform(1.5, 3.5), rng.uniform(-1, 1), side)
                )
                s += rng.exponential(1.0 / density) + 2.0
        trees = np.array(rows).reshape(-1, 6)
        # where the road bends back near itself a tree may fall on another stretch of it: drop those
        clear = shapely.distance(road.drivable_area(), shapely.points(trees[:, :2])) > 2.0 + trees[:, 3] * 0.5
        cache["trees"] = trees[clear]
    return cache["trees"]


class _Trees:
    """The roadside trees near one view, projected at once; drawn one by one in painter's order."""

    def __init__(self, view: _View, trees: np.ndarray) -> None:
        near = np.hypot(trees[:, 0] - view.pos[0], trees[:, 1] - view.pos[1]) < OBJECT_RANGE
        t = trees[near]
        base = view.to_cam(np.stack([t[:, 0], t[:, 1], np.zeros(len(t))], -1))
        top = view.to_cam(np.stack([t[:, 0], t[:, 1], t[:, 2]], -1))
        crown = view.to_cam(np.stack([t[:, 0], t[:, 1], t[:, 2] + 0.7 * t[:, 3]], -1))
        f = view.k[0, 0]
        keep = (base[:, 2] > NEAR) & (top[:, 2] > NEAR) & (crown[:, 2] > NEAR + t[:, 3])
        # whole crown left or right of the image: not drawn
        u = f * crown[:, 0] / np.maximum(crown[:, 2], NEAR) + view.k[0, 2]
        r_px = f * t[:, 3] / np.maximum(crown[:, 2], NEAR)
        keep &= (u + r_px > 0) & (u - r_px < view.width)
        t, base, top, crown, r_px = t[keep], base[keep], top[keep], crown[keep], r_px[keep]
        self.dist = np.linalg.norm(base, axis=1)
        haze = _haze(self.dist)[:, None]
        green = np.array([48.0, 92.0, 40.0]) + t[:, 4:5] * np.array([14.0, 18.0, 8.0])
        self.bark = (np.array([70.0, 52.0, 36.0]) * (1 - haze) + HAZE * haze).astype(np.int32).tolist()
        self.leaf = (green * (1 - haze) + HAZE * haze).astype(np.int32).tolist()
        self.light = (np.minimum(green * 1.25, 255) * (1 - haze) + HAZE * haze).astype(np.int32).tolist()
        self.base = view.pixels(base).tolist()
        self.top = view.pixels(top).tolist()
        self.crown = view.pixels(crown).tolist()
        self.sun = view.pixels(crown + (np.array([-0.3, -0.3, 0.0]) @ view.rot.T)[None] * t[:, 3:4]).tolist()
        self.r_px = np.round(r_px * _SCALE).astype(int).tolist()
        self.thick = np.maximum(1, f * 0.35 / base[:, 2]).astype(int).tolist()

    def draw(self, img: np.ndarray, j: int) -> None:
        cv2.line(img, self.base[j], self.top[j], self.bark[j], self.thick[j], cv2.LINE_AA, SHIFT)
        cv2.circle(img, self.crown[j], self.r_px[j], self.leaf[j], -1, cv2.LINE_AA, SHIFT)
        cv2.circle(img, self.sun[j], int(self.r_px[j] * 0.6), self.light[j], -1, cv2.LINE_AA, SHIFT)


# ---------------------------------------------------------------------------------------------


# Scenario furniture: stop lines, zebra crossings, signal gantries


def _ground_quad(road, s0: float, s1: float, d0: float, d1: float) -> np.ndarray:
    """(4, 3) a patch of ground between arc lengths s0..s1 and offsets d0..d1."""
    pts = np.stack([road.point(s0, d0), road.point(s1, d0), road.point(s1, d1), road.point(s0, d1)])
    return np.concatenate([pts, np.zeros((4, 1))], -1)


def _mark_quads(log: SynthLog) -> list[tuple[float, list[np.ndarray]]]:
    """[(arc length, ground quads (4, 3))] of every stop line and zebra crossing of the log.

    They are fixed in the world, so they are built once per log (kept in the road's cache) instead of
    once per image: the same arithmetic, a third of a scenario log's rendering time.
    """
    cache = log.road._cache
    key = ("marks", len(log.signals), len(log.crossings))
    if key not in cache:
        road, lw = log.road, log.road.lane_width
        marks = [
            (sig.s_line, [_ground_quad(road, sig.s_line - 0.45, sig.s_line, -lw + 0.1, -0.1)])
            for sig in log.signals
        ]
        for cr in log.crossings:
            s0, s1 = cr.s - CROSSING_WIDTH / 2, cr.s + CROSSING_WIDTH / 2
            stripes = [_ground_quad(road, s0, s1, d, d + 0.5) for d in np.arange(-lw + 0.25, lw - 0.25, 1.0)]
            marks.append((cr.s, stripes))
        cache[key] = marks
    return cache[key]


def _draw_marks(img: np.ndarray, view: _View, log: SynthLog, s_cam: float) -> None:
    """Stop lines across the ego lane and zebra stripes across both lanes, on the road surface."""
    quads = [q for s, group in _mark_quads(log) if abs(s - s_cam) < MARKING_RANGE for q in group]
    for q in quads:
        poly = view.polygon(view.to_cam(q))
        if poly is not None and len(poly) >= 3:
            cv2.fillPoly(img, [poly], MARKING, cv2.LINE_AA, SHIFT)


def _global_box(
    road, s: float, d: float, ds: float, dd: float, z0: float, z1: float
) -> tuple[np.ndarray, np.ndarray]:
    """(8, 3) corners (in _box's order) of a box aligned with the road at (s, d), extents ds x dd,
    and its (3, 3) rotation (box frame -> global)."""
    h = float(road.heading_at(s))
    c, sn = math.cos(h), math.sin(h)
    local = _box(-ds / 2, ds / 2, -dd / 2, dd / 2, z0, z1)
    centre = road.point(s, d)
    xy = local[:, :2] @ np.array([[c, sn], [-sn, c]]) + centre
    return np.concatenate([xy, local[:, 2:]], -1), np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])


def _draw_signal(img: np.ndarray, view: _View, log: SynthLog, sig, i: int) -> None:
    """A gantry on the right shoulder, beyond the junction, with a three-lamp head over the ego lane,
    facing the ego."""
    road = log.road
    lw, sw = road.lane_width, road.shoulder_width
    width, height, depth = SIGNAL_HEAD
    s_head = sig.s_head
    top = SIGNAL_HEAD_BOTTOM + height
    d_pole = -(lw + sw - 0.4)
    dist = float(np.linalg.norm(road.point(s_head, -lw / 2) - view.pos[:2]))
    parts = [
        (_global_box(road, s_head, d_pole, 0.3, 0.3, 0.0, top), np.array([90.0, 92.0, 96.0])),
        (
            _global_box(road, s_head, (d_pole - lw / 2) / 2, 0.25, abs(d_pole + lw / 2), top - 0.3, top),
            np.array([90.0, 92.0, 96.0]),
        ),
        (
            _global_box(road, s_head, -lw / 2, depth, width, SIGNAL_HEAD_BOTTOM, top),
            np.array([28.0, 28.0, 30.0]),
        ),
    ]
    for (corners, rot), color in parts:
        for ids, nrm in _FACES:
            face = corners[list(ids)]
            if float(np.dot(view.pos - face.mean(0), rot @ np.asarray(nrm))) <= 0:  # faces away
                continue
            poly = view.polygon(view.to_cam(face))
            if poly is not None and len(poly) >= 3:
                shade = 1.0 if nrm[2] != 0 else 0.75 + 0.25 * abs(nrm[0])
                cv2.fillPoly(img, [poly], _fog(color * shade, dist), cv2.LINE_AA, SHIFT)
    s_face = s_head - depth / 2 - 0.02
    s_cam_here, _ = road.project(view.pos[:2])
    if s_cam_here >= s_face:  # seen from behind: the lamps face the other way
        return
    state = sig.lamps[i] if len(sig.lamps) > i else None
    for k, lamp in enumerate(("red", "amber", "green")):
        zc = top - (k + 0.5) * height / 3
        off, on = SIGNAL_LAMPS[lamp]
        h = float(road.heading_at(s_face))
        n = np.array([-math.sin(h), math.cos(h)])
        c = road.point(s_face, -lw / 2)
        half = LAMP_SIZE / 2
        quad = np.array(
            [
                [*(c - half * n), zc - half],
                [*(c + half * n), zc - half],
                [*(c + half * n), zc + half],
                [*(c - half * n), zc + half],
            ]
        )
        poly = view.polygon(view.to_cam(quad))
        if poly is not None and len(poly) >= 3:
            lit = state == lamp
            color = on if lit else off
            # a lit lamp glows through the haze: it is what must be read from far away
            cv2.fillPoly(img, [poly], _fog(color, dist * (0.3 if lit else 1.0)), cv2.LINE_AA, SHIFT)


def jpeg(rgb: np.ndarray, quality: int) -> bytes:
    """A rendered (H, W, 3) uint8 RGB image as JPEG bytes at `quality`, as every synthetic format
    stores its camera frames."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def render(log: SynthLog, i: int, camera: Camera, yaw_offset: float = 0.0) -> np.ndarray:
    """(H, W, 3) uint8 RGB image of step `i` seen by `camera` (mounted on the ego via sensor2ego).

    `yaw_offset` (rad, left positive) renders as if the ego were turned by that much about its centre.
    """
    ex, ey, eyaw = float(log.ego[i, 0]), float(log.ego[i, 1]), float(log.ego[i, 3]) + yaw_offset
    view = _View(camera, ex, ey, eyaw)
    W = camera.width
    img = _background(camera)[0].copy()
    road = log.road
    s_cam, _ = road.project(view.pos[:2])
    _draw_road(img, view, road, s_cam)
    if log.signals or log.crossings:
        _draw_marks(img, view, log, s_cam)
    _apply_fog(img, camera)

    # objects in painter's order: far to near
    objects: list[tuple[float, int, int]] = []
    f, cx = view.k[0, 0], view.k[0, 2]
    for j, tr in enumerate(log.tracks):
        if not tr.present(i):
            continue
        st = tr.states[i]
        pc = view.to_cam(np.array([st[0], st[1], tr.height / 2]))
        reach = 0.5 * math.sqrt(tr.length**2 + tr.width**2 + tr.height**2)  # bounding sphere
        depth = pc[2] + reach
        if depth < NEAR or math.hypot(pc[0], pc[2]) > OBJECT_RANGE:
            continue
        if pc[2] - reach > NEAR:  # wholly in front: skip it when it is wholly left or right of the image
            if (
                f * (pc[0] + reach) / (pc[2] - reach) + cx < 0
                or f * (pc[0] - reach) / (pc[2] - reach) + cx > W
            ):
                continue
        objects.append((float(np.linalg.norm(pc)), 0, j))
    for j, sig in enumerate(log.signals):
        pc = view.to_cam(np.array([*road.point(sig.s_head, -road.lane_width / 2), SIGNAL_HEAD_BOTTOM]))
        if pc[2] > -5.0 and float(np.linalg.norm(pc)) < OBJECT_RANGE:
            objects.append((float(np.linalg.norm(pc)), 2, j))
    trees = _Trees(view, _scenery(road))
    objects.extend((float(d), 1, j) for j, d in enumerate(trees.dist))
    objects.sort(key=lambda o: -o[0])
    for _, kind, j in objects:
        if kind == 0:
            tr = log.tracks[j]
            braking = bool(tr.brake[i]) if tr.brake is not None else False
            blink = bool(tr.blinker[i]) if tr.blinker is not None else False
            _draw_vehicle(img, view, tr, tr.states[i], braking, blink)
        elif kind == 2:
            _draw_signal(img, view, log, log.signals[j], i)
        else:
            trees.draw(img, j)
    return img


__all__ = ["camera", "front_camera", "jpeg", "render"]
