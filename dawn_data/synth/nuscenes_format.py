"""The procedural world written as a nuScenes release that the official devkit loads.

Layout (v1.0-mini): the 13 tables under `v1.0-mini/`, CAM_FRONT keyframes (2 Hz) under
`samples/CAM_FRONT/` and the 10 Hz steps between them under `sweeps/CAM_FRONT/`, a LIDAR_TOP
keyframe point cloud per sample under `samples/LIDAR_TOP/` (the devkit's reference sensor, and
where `num_lidar_pts` comes from), one semantic-prior PNG per map record under `maps/`, the map
expansion `maps/expansion/<location>.json` with drivable area and lanes, and the CAN bus
expansion `can_bus/<scene>_{pose,vehicle_monitor,meta,route}.json` (the pose message at the
simulation rate, 10 Hz, where the release logs it at 50 Hz).

Every token is an md5 of (seed, table, key), so the same seed gives byte-identical files.
One log per scene; every log of a corpus shares one location and the world's global frame.

Where the world and the real release differ, the world wins and the tables say so honestly:
the ego pose is the world's (the centre of the ego box on the ground, where nuScenes uses the
rear axle; the camera extrinsics are relative to it, so projections stay exact), the location
is a devkit location (the devkit refuses other map names), there is no radar
(`num_radar_pts` = 0), and visibility is measured in the one front camera without occlusion.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
import zlib
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
from shapely.geometry import LineString, MultiPolygon, Point, Polygon
from shapely.ops import unary_union

from dawn_data.geometry import (
    from_ego_frame,
    matrix_to_quaternion_wxyz,
    to_ego_frame,
    yaw_matrix,
    yaw_to_quaternion_wxyz,
)
from dawn_data.records import Agent, Camera
from dawn_data.sources.nuscenes import TABLES
from dawn_data.staging import staged_folder
from dawn_data.synth import render
from dawn_data.synth.parallel import Progress, map_logs
from dawn_data.synth.world import SynthLog, simulate_log

VERSION = "v1.0-mini"
CAMERA = "CAM_FRONT"
LIDAR = "LIDAR_TOP"
IMAGE_SIZE = (800, 450)  # W x H; half the real 1600x900, same aspect
JPEG_QUALITY = 90
KEYFRAME_HZ = 2.0
MAP_VERSION = "1.3"  # the oldest map expansion version the devkit accepts
MAP_RESOLUTION_M = 0.1  # the devkit assumes 10 px/m for every semantic-prior PNG
MAP_TOLERANCE_M = 0.01  # expansion polygons and lines are simplified to within 1 cm
# The devkit only opens the map expansion of its four locations; the world drives on the right.
DEFAULT_LOCATION = "boston-seaport"
VEHICLE = "n000"

# The official v1.0-mini scenes (nuscenes.utils.splits mini_train + mini_val) in number order, so
# the first logs get the official split (train, and val for the 2nd and 7th); later logs are
# numbered past the last official scene (1110) and count as train.
MINI_SCENES = (
    "scene-0061",
    "scene-0103",
    "scene-0553",
    "scene-0655",
    "scene-0757",
    "scene-0796",
    "scene-0916",
    "scene-1077",
    "scene-1094",
    "scene-1100",
)
FIRST_EXTRA_SCENE = 2001

# nuScenes category table in the lidarseg index order (the `index` field of v1.0 category.json).
CATEGORIES = (
    ("noise", "Any lidar return that does not correspond to a physical object."),
    ("animal", "All animals, e.g. cats, rats, dogs, deer, birds."),
    ("human.pedestrian.adult", "Adult subcategory."),
    ("human.pedestrian.child", "Child subcategory."),
    ("human.pedestrian.construction_worker", "Construction worker."),
    ("human.pedestrian.personal_mobility", "A small electric or self-propelled vehicle."),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.stroller", "Strollers."),
    ("human.pedestrian.wheelchair", "Wheelchairs."),
    ("movable_object.barrier", "Temporary road barrier placed in the scene."),
    ("movable_object.debris", "Movable object that is left on the driveable surface."),
    ("movable_object.pushable_pullable", "Objects that a pedestrian may push or pull."),
    ("movable_object.trafficcone", "All types of traffic cone."),
    ("static_object.bicycle_rack", "Area or device intended to park or secure the bicycles in a row."),
    ("vehicle.bicycle", "Human or electric powered 2-wheeled vehicle designed to travel at lower speeds."),
    ("vehicle.bus.bendy", "Bendy bus subcategory."),
    ("vehicle.bus.rigid", "Rigid bus subcategory."),
    ("vehicle.car", "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, SUVs."),
    ("vehicle.construction", "Vehicles primarily designed for construction."),
    ("vehicle.emergency.ambulance", "All types of ambulances."),
    ("vehicle.emergency.police", "All types of police vehicles."),
    ("vehicle.motorcycle", "Gasoline or electric powered 2-wheeled vehicle designed to move rapidly."),
    ("vehicle.trailer", "Any vehicle trailer."),
    ("vehicle.truck", "Vehicles primarily designed to haul cargo."),
    ("flat.driveable_surface", "All paved or unpaved surfaces that a car can drive on."),
    ("flat.other", "All other forms of horizontal ground-level structures."),
    ("flat.sidewalk", "Sidewalk, pedestrian walkways, bike paths, etc."),
    ("flat.terrain", "Natural horizontal surfaces such as ground level horizontal vegetation."),
    ("static.manmade", "Includes man-made structures but not limited to buildings, walls, guard rails."),
    ("static.other", "Points in the background that are not distinguishable."),
    ("static.vegetation", "Any vegetation in the frame that is higher than the ground."),
    ("vehicle.ego", "The vehicle on which the sensors are mounted."),
)
ATTRIBUTES = (
    ("vehicle.moving", "Vehicle is moving."),
    (
        "vehicle.stopped",
        "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move.",
    ),
    (
        "vehicle.parked",
        "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    ),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
)
# The devkit's visibility table: tokens "1".."4" for the visible fraction of the box.
VISIBILITY = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)
MOVING_SPEED = 0.5  # m/s; below it a vehicle that is not parked counts as stopped

# LIDAR_TOP: a 32-beam spinning lidar (nuScenes uses a Velodyne HDL-32E) on the roof.
LIDAR_TRANSLATION = (0.94, 0.0, 1.84)  # ego frame, metres
LIDAR_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)
LIDAR_AZIMUTH_STEP_DEG = 1.0
LIDAR_RANGE_M = 70.0


def token(seed: int, *key: object) -> str:
    """A 32-hex token, deterministic for (seed, key)."""
    return hashlib.md5("/".join(str(k) for k in ("dawn-synth-nuscenes", seed, *key)).encode()).hexdigest()


def scene_names(logs: int) -> list[str]:
    """Scene names of the first `logs` logs: the official mini names first, then numbered ones."""
    extra = [f"scene-{FIRST_EXTRA_SCENE + i:04d}" for i in range(max(0, logs - len(MINI_SCENES)))]
    return (list(MINI_SCENES) + extra)[:logs]


def yaw_quaternion(yaw: float) -> list[float]:
    """wxyz quaternion of a rotation by `yaw` about z, as the tables store it."""
    return [float(v) for v in yaw_to_quaternion_wxyz(yaw)]


def map_location(world_location: str | None) -> str:
    """The devkit location to file the corpus under: the world's own if the devkit knows it."""
    known = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")
    return world_location if world_location in known else DEFAULT_LOCATION


# ---------------------------------------------------------------------------------------------
# Per-box quantities the devkit stores: visibility bin, attribute, lidar returns


def box_points(agent: Agent, n: int = 3) -> np.ndarray:
    """(n^3, 3) points on a regular grid filling the box, global frame."""
    u = np.linspace(-0.5, 0.5, n)
    g = np.stack(np.meshgrid(u, u, u, indexing="ij"), -1).reshape(-1, 3) * [
        agent.length,
        agent.width,
        agent.height,
    ]
    x, y = from_ego_frame(g[:, 0], g[:, 1], agent.x, agent.y, agent.yaw)
    return np.stack([x, y, agent.z + g[:, 2]], axis=1)


def visibility_token(agent: Agent, ego: np.ndarray, camera: Camera) -> str:
    """Visibility bin from the fraction of the box that projects into the camera image.

    nuScenes measures visibility over all six cameras with occlusion; this corpus has one
    camera and no occlusion test, so the fraction is that of 27 box points in the front view.
    """
    pts = box_points(agent)  # (27, 3) global
    ex, ey = to_ego_frame(pts[:, 0], pts[:, 1], ego[0], ego[1], ego[3])
    in_ego = np.stack([ex, ey, pts[:, 2] - ego[2], np.ones(len(pts))])  # (4, 27)
    cam = np.linalg.inv(camera.sensor2ego) @ in_ego  # (4, 27) camera frame, z forward
    depth = cam[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (camera.intrinsics @ cam[:3]) / depth
    inside = (depth > 0.1) & (uv[0] >= 0) & (uv[0] < camera.width) & (uv[1] >= 0) & (uv[1] < camera.height)
    frac = float(inside.mean())
    return "1" if frac < 0.4 else "2" if frac < 0.6 else "3" if frac < 0.8 else "4"


def attribute_name(category: str, role: str, speed: float) -> str | None:
    if category.startswith("vehicle.bicycle") or category.startswith("vehicle.motorcycle"):
        return "cycle.with_rider"
    if category.startswith("vehicle."):
        if role == "parked":
            return "vehicle.parked"
        return "vehicle.moving" if speed >= MOVING_SPEED else "vehicle.stopped"
    if category.startswith("human.pedestrian"):
        return "pedestrian.moving" if speed >= MOVING_SPEED else "pedestrian.standing"
    return None


def lidar_rays() -> np.ndarray:
    """(R, 3) unit ray directions of one lidar revolution, sensor frame (x forward, z up)."""
    el = np.deg2rad(LIDAR_ELEVATIONS_DEG)[:, None]
    az = np.deg2rad(np.arange(0.0, 360.0, LIDAR_AZIMUTH_STEP_DEG))[None, :]
    d = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), -1)
    return d.reshape(-1, 3)


def lidar_sweep(ego: np.ndarray, agents: list[Agent]) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast one revolution against the flat ground and the agent boxes.

    Returns the points (P, 5) float32 [x, y, z, intensity, ring] in the sensor frame (the
    devkit's .pcd.bin layout) and the number of returns on each agent (B,).
    """
    rays = lidar_rays()  # (R, 3)
    ring = np.repeat(np.arange(len(LIDAR_ELEVATIONS_DEG)), len(rays) // len(LIDAR_ELEVATIONS_DEG))
    origin = np.asarray(LIDAR_TRANSLATION)  # ego frame; the ground is z = 0 there
    with np.errstate(divide="ignore", invalid="ignore"):
        t_best = np.where(rays[:, 2] < 0, -origin[2] / rays[:, 2], np.inf)
    hit = np.full(len(rays), -1)  # -1 ground, else agent index
    for b, a in enumerate(agents):
        dx, dy = a.x - ego[0], a.y - ego[1]
        if math.hypot(dx, dy) > LIDAR_RANGE_M + math.hypot(a.length, a.width):
            continue
        # Ray origin and directions in the box frame, then the slab test.
        centre = np.array([*to_ego_frame(a.x, a.y, ego[0], ego[1], ego[3]), a.z - ego[2]])
        rot = yaw_matrix(a.yaw - ego[3]).T  # ego -> box
        o = rot @ (origin - centre)
        d = rays @ rot.T
        half = np.array([a.length, a.width, a.height]) / 2.0
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half - o) / d, (half - o) / d
        t_near = np.minimum(t1, t2).max(axis=1)  # a NaN (ray on a slab face) counts as a miss
        t_far = np.maximum(t1, t2).min(axis=1)
        closer = (t_near <= t_far) & (t_near > 0) & (t_near < t_best)
        t_best = np.where(closer, t_near, t_best)
        hit = np.where(closer, b, hit)
    keep = t_best <= LIDAR_RANGE_M
    xyz = rays[keep] * t_best[keep, None]  # sensor frame (no rotation from the ego frame)
    intensity = np.where(hit[keep] < 0, 8.0, 40.0)
    points = np.column_stack([xyz, intensity, ring[keep]]).astype(np.float32)
    counts = np.bincount(hit[keep][hit[keep] >= 0], minlength=len(agents))
    return points, counts


# ---------------------------------------------------------------------------------------------
# Map: semantic-prior PNG and map expansion


def polygons_of(geometry: Polygon | MultiPolygon) -> list[Polygon]:
    if geometry.is_empty:
        return []
    return list(geometry.geoms) if isinstance(geometry, MultiPolygon) else [geometry]


def write_mask_png(path: Path, drivable: list[Polygon], canvas: tuple[float, float], band: int = 512) -> None:
    """8-bit grey PNG at 10 px/m, 255 on the drivable area; row 0 is the canvas top (y = canvas[1]).

    The devkit's convention puts the global origin at the bottom-left pixel, so the mask spans
    (0, 0) to `canvas` and can reach hundreds of megapixels; it is rasterised and deflated one
    band of rows at a time so memory stays at one band.
    """
    w, h = int(math.ceil(canvas[0] / MAP_RESOLUTION_M)), int(math.ceil(canvas[1] / MAP_RESOLUTION_M))
    rings = []  # (ring pixels (K, 2) int32 in full-image rows, fill value)
    for poly in drivable:
        for ring, value in [(poly.exterior, 255)] + [(r, 0) for r in poly.interiors]:
            xy = np.asarray(ring.coords)[:, :2]
            px = np.stack([xy[:, 0] / MAP_RESOLUTION_M, h - xy[:, 1] / MAP_RESOLUTION_M], 1)
            rings.append((np.round(px).astype(np.int32), value))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    deflate = zlib.compressobj(6)
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)))
        for top in range(0, h, band):
            rows = min(band, h - top)
            mask = np.zeros((rows, w + 1), dtype=np.uint8)  # column 0: PNG filter byte (none)
            for px, value in rings:
                if px[:, 1].max() >= top and px[:, 1].min() < top + rows:
                    # Polygons are drawn shifted into the band; column 0 is reserved.
                    cv2.fillPoly(mask, [px + np.array([1, -top], dtype=np.int32)], value)
            mask[:, 0] = 0
            data = deflate.compress(mask.tobytes())
            if data:
                f.write(chunk(b"IDAT", data))
        f.write(chunk(b"IDAT", deflate.flush()) + chunk(b"IEND", b""))


class MapExpansion:
    """Builds the layers of one `maps/expansion/<location>.json`."""

    LAYERS = (
        "polygon",
        "line",
        "node",
        "drivable_area",
        "road_segment",
        "road_block",
        "lane",
        "ped_crossing",
        "walkway",
        "stop_line",
        "carpark_area",
        "road_divider",
        "lane_divider",
        "traffic_light",
        "lane_connector",
    )

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.layers: dict[str, list[dict]] = {name: [] for name in self.LAYERS}
        self.arcline_path_3: dict[str, list[dict]] = {}
        self.connectivity: dict[str, dict] = {}
        self._count = 0

    def _token(self, kind: str) -> str:
        self._count += 1
        return token(self.seed, "map", kind, self._count)

    def nodes(self, coords: np.ndarray) -> list[str]:
        out = []
        for x, y in np.asarray(coords)[:, :2]:
            out.append(self._token("node"))
            self.layers["node"].append({"token": out[-1], "x": float(x), "y": float(y)})
        return out

    def polygon(self, poly: Polygon) -> str:
        # Straight stretches need few nodes; 1 cm keeps the shape of the tightest bend.
        poly = poly.simplify(MAP_TOLERANCE_M, preserve_topology=True)
        # Ring coordinates repeat the first vertex at the end; the devkit closes rings itself.
        exterior = self.nodes(np.asarray(poly.exterior.coords)[:-1])
        holes = [{"node_tokens": self.nodes(np.asarray(r.coords)[:-1])} for r in poly.interiors]
        tok = self._token("polygon")
        self.layers["polygon"].append({"token": tok, "exterior_node_tokens": exterior, "holes": holes})
        return tok

    def line(self, coords: np.ndarray) -> tuple[str, list[str]]:
        nodes = self.nodes(np.asarray(LineString(coords).simplify(MAP_TOLERANCE_M).coords))
        tok = self._token("line")
        self.layers["line"].append({"token": tok, "node_tokens": nodes})
        return tok, nodes

    def add_road(
        self, drivable: Polygon, lanes: dict[str, tuple[Polygon, np.ndarray]], markings: dict
    ) -> None:
        """One log's road: drivable area + road segment, lanes with centrelines, dividers."""
        polys = polygons_of(drivable)
        da_token = self._token("drivable_area")
        poly_tokens = [self.polygon(p) for p in polys]
        self.layers["drivable_area"].append({"token": da_token, "polygon_tokens": poly_tokens})
        for pt in poly_tokens:
            self.layers["road_segment"].append(
                {
                    "token": self._token("road_segment"),
                    "polygon_token": pt,
                    "is_intersection": False,
                    "drivable_area_token": da_token,
                }
            )
        dividers = []  # (polyline (K, 2), segments)
        for name in sorted(markings):
            line_token, nodes = self.line(markings[name])
            # The world paints its centre line dashed and the lane edges solid.
            kind = "DOUBLE_DASHED_WHITE" if "center" in name else "SINGLE_SOLID_WHITE"
            segments = [{"node_token": n, "segment_type": kind} for n in nodes]
            dividers.append((np.asarray(markings[name]), segments))
            self.layers["lane_divider"].append(
                {
                    "token": self._token("lane_divider"),
                    "line_token": line_token,
                    "lane_divider_segments": segments,
                }
            )
        for name in sorted(lanes):
            poly, centre = lanes[name]
            lane_token = self._token("lane")
            ends = [self.line(edge_across(poly, centre, at))[0] for at in (0, -1)]
            sides = lane_sides(centre, poly, dividers)
            self.layers["lane"].append(
                {
                    "token": lane_token,
                    "polygon_token": self.polygon(poly),
                    "lane_type": "CAR",
                    "from_edge_line_token": ends[0],
                    "to_edge_line_token": ends[1],
                    "left_lane_divider_segments": sides["left"],
                    "right_lane_divider_segments": sides["right"],
                }
            )
            self.arcline_path_3[lane_token] = arcline_paths(centre)
            self.connectivity[lane_token] = {"incoming": [], "outgoing": []}

    def to_json(self, canvas: tuple[float, float]) -> dict:
        return {
            "version": MAP_VERSION,
            "canvas_edge": [float(canvas[0]), float(canvas[1])],
            **self.layers,
            "arcline_path_3": self.arcline_path_3,
            "connectivity": self.connectivity,
        }


def edge_across(poly: Polygon, centre: np.ndarray, at: int) -> np.ndarray:
    """(2, 2) segment across the lane at its first (at=0) or last (at=-1) centreline point."""
    i, j = (0, 1) if at == 0 else (-2, -1)
    p = centre[at]
    d = centre[j] - centre[i]
    n = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9)
    half = poly.exterior.distance(Point(p)) if poly.contains(Point(p)) else 1.0
    return np.stack([p - n * half, p + n * half])


def lane_sides(centre: np.ndarray, poly: Polygon, dividers: list[tuple[np.ndarray, list[dict]]]) -> dict:
    """Divider segments bounding a lane on its left and right, in the lane's direction of travel."""
    mid = len(centre) // 2
    tangent = centre[min(mid + 1, len(centre) - 1)] - centre[max(mid - 1, 0)]
    boundary = poly.exterior
    out: dict[str, list[dict]] = {"left": [], "right": []}
    for line, segments in dividers:
        # A divider bounds the lane if it lies on the lane's outline (not one lane further).
        k = int(np.argmin(np.sum((line - centre[mid]) ** 2, axis=1)))
        if boundary.distance(Point(line[k])) > 0.05:
            continue
        side = "left" if float(np.cross(tangent, line[k] - centre[mid])) > 0 else "right"
        # Segments follow the lane's direction of travel.
        along = np.dot(line[-1] - line[0], centre[-1] - centre[0]) >= 0
        out[side] = segments if along else segments[::-1]
    return out


def arcline_paths(centre: np.ndarray, step_m: float = 5.0) -> list[dict]:
    """The lane centreline as a chain of circular arcs (the devkit's arcline_path_3 records).

    Each record runs from one resampled centreline point to the next, starting with the local
    tangent; a single-arc path ('LSL'/'RSR' with only its first segment non-zero) reaches the
    next point exactly.
    """
    line = LineString(centre)
    n = max(2, int(math.ceil(line.length / step_m)) + 1)
    pts = np.array([line.interpolate(d).coords[0] for d in np.linspace(0.0, line.length, n)])
    tangents = np.gradient(pts, axis=0)
    out = []
    for k in range(n - 1):
        p0, p1 = pts[k], pts[k + 1]
        yaw0 = math.atan2(tangents[k, 1], tangents[k, 0])
        chord_vec = p1 - p0
        chord = float(np.hypot(*chord_vec))
        delta = math.remainder(math.atan2(chord_vec[1], chord_vec[0]) - yaw0, 2 * math.pi)
        if abs(delta) < 1e-6:
            shape, radius, lengths, yaw1 = "LSL", 1e6, [0.0, chord, 0.0], yaw0
        else:
            radius = chord / (2.0 * abs(math.sin(delta)))
            shape = "LSL" if delta > 0 else "RSR"
            lengths, yaw1 = [2.0 * abs(delta) * radius, 0.0, 0.0], yaw0 + 2.0 * delta
        out.append(
            {
                "id": k,
                "start_pose": [float(p0[0]), float(p0[1]), yaw0],
                "end_pose": [float(p1[0]), float(p1[1]), math.remainder(yaw1, 2 * math.pi)],
                "shape": shape,
                "radius": float(radius),
                "segment_length": [float(v) for v in lengths],
            }
        )
    return out


def lane_centreline(poly: Polygon, centerline: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(M, 2) centreline of one lane polygon, in its direction of travel (right-hand traffic).

    The lane runs parallel to the road centre line at the signed lateral offset of its own
    centroid; a lane left of the centre line carries the opposite direction.
    """
    normal = np.stack([-np.sin(heading), np.cos(heading)], -1)  # (M, 2), pointing left
    c = np.asarray(poly.representative_point().coords[0])
    k = int(np.argmin(np.sum((centerline - c) ** 2, axis=1)))
    offset = float(np.dot(c - centerline[k], normal[k]))  # > 0: left of the centre line
    pts = centerline + offset * normal
    return pts[::-1].copy() if offset > 0 else pts


# ---------------------------------------------------------------------------------------------
# Tables


class Tables:
    """The 13 devkit tables of one corpus, filled log by log."""

    NAMES = TABLES  # the reader's list: what one writes the other requires

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.rows: dict[str, list[dict]] = {name: [] for name in self.NAMES}
        self.category_token = {name: token(seed, "category", name) for name, _ in CATEGORIES}
        self.attribute_token = {name: token(seed, "attribute", name) for name, _ in ATTRIBUTES}
        self.sensor_token = {CAMERA: token(seed, "sensor", CAMERA), LIDAR: token(seed, "sensor", LIDAR)}
        for i, (name, desc) in enumerate(CATEGORIES):
            self.rows["category"].append(
                {"token": self.category_token[name], "name": name, "description": desc, "index": i}
            )
        for name, desc in ATTRIBUTES:
            self.rows["attribute"].append(
                {"token": self.attribute_token[name], "name": name, "description": desc}
            )
        for tok, level, desc in VISIBILITY:
            self.rows["visibility"].append({"description": desc, "token": tok, "level": level})
        for channel, modality in ((CAMERA, "camera"), (LIDAR, "lidar")):
            self.rows["sensor"].append(
                {"token": self.sensor_token[channel], "channel": channel, "modality": modality}
            )

    def add(self, table: str, **record: object) -> dict:
        self.rows[table].append(record)
        return record

    def linked(self, table: str, records: list[dict]) -> None:
        """Fill prev/next of records that follow each other in time."""
        for a, b in zip(records, records[1:]):
            a["next"], b["prev"] = b["token"], a["token"]


def add_log(
    tables: Tables, sim: SynthLog, index: int, scene: str, location: str, camera: Camera
) -> list[tuple]:
    """Tables of one log; returns the files to write: (relative path, ("jpg", step) | ("pcd", bytes))."""
    seed, n = tables.seed, sim.n
    every = max(1, round(sim.hz / KEYFRAME_HZ))
    keys = list(range(0, n, every))
    t_us = np.asarray(sim.t_us, dtype=np.int64)
    start = datetime.fromtimestamp(int(t_us[0]) / 1e6, tz=timezone.utc)
    logfile = f"{VEHICLE}-{start:%Y-%m-%d-%H-%M-%S}+0000"
    log_token = token(seed, "log", index)
    tables.add(
        "log",
        token=log_token,
        logfile=logfile,
        vehicle=VEHICLE,
        date_captured=f"{start:%Y-%m-%d}",
        location=location,
    )
    scene_token = token(seed, "scene", index)
    sample_tokens = [token(seed, "sample", index, k) for k in range(len(keys))]

    samples = [
        tables.add(
            "sample",
            token=sample_tokens[k],
            timestamp=int(t_us[j]),
            prev="",
            next="",
            scene_token=scene_token,
        )
        for k, j in enumerate(keys)
    ]
    tables.linked("sample", samples)
    roles = sorted({t.role for t in sim.tracks})
    tables.add(
        "scene",
        token=scene_token,
        log_token=log_token,
        nbr_samples=len(keys),
        first_sample_token=sample_tokens[0],
        last_sample_token=sample_tokens[-1],
        name=scene,
        description=f"Synthetic drive, {len(sim.tracks)} agents ({', '.join(roles) or 'none'})",
    )

    cam_cs = token(seed, "calibrated_sensor", index, CAMERA)
    tables.add(
        "calibrated_sensor",
        token=cam_cs,
        sensor_token=tables.sensor_token[CAMERA],
        translation=[float(v) for v in camera.sensor2ego[:3, 3]],
        rotation=[float(v) for v in matrix_to_quaternion_wxyz(camera.sensor2ego[:3, :3])],
        camera_intrinsic=[[float(v) for v in row] for row in camera.intrinsics],
    )
    lidar_cs = token(seed, "calibrated_sensor", index, LIDAR)
    tables.add(
        "calibrated_sensor",
        token=lidar_cs,
        sensor_token=tables.sensor_token[LIDAR],
        translation=list(LIDAR_TRANSLATION),
        rotation=[1.0, 0.0, 0.0, 0.0],
        camera_intrinsic=[],
    )

    def ego_pose(channel: str, j: int) -> str:
        x, y, z, yaw = (float(v) for v in sim.ego[j, :4])
        tok = token(seed, "ego_pose", index, channel, j)
        tables.add(
            "ego_pose", token=tok, timestamp=int(t_us[j]), rotation=yaw_quaternion(yaw), translation=[x, y, z]
        )
        return tok

    files: list[tuple] = []
    # Camera: every simulation step; keyframes at 2 Hz, the steps between are sweeps that belong
    # to the next keyframe (the devkit interpolates boxes between the previous sample and it).
    cam_records = []
    for j in range(n):
        is_key = j % every == 0
        k = min(-(-j // every), len(keys) - 1)
        folder = "samples" if is_key else "sweeps"
        filename = f"{folder}/{CAMERA}/{logfile}__{CAMERA}__{int(t_us[j])}.jpg"
        cam_records.append(
            tables.add(
                "sample_data",
                token=token(seed, "sample_data", index, CAMERA, j),
                sample_token=sample_tokens[k],
                ego_pose_token=ego_pose(CAMERA, j),
                calibrated_sensor_token=cam_cs,
                timestamp=int(t_us[j]),
                fileformat="jpg",
                is_key_frame=is_key,
                height=camera.height,
                width=camera.width,
                filename=filename,
                prev="",
                next="",
            )
        )
        files.append((filename, ("jpg", j)))
    tables.linked("sample_data", cam_records)

    # Annotations at keyframes, with the lidar keyframe that counts their returns.
    tracks = {t.track_id: t for t in sim.tracks}
    by_instance: dict[str, list[dict]] = {}
    instance_category: dict[str, str] = {}
    lidar_records = []
    for k, j in enumerate(keys):
        agents = sim.agents_at(j)
        points, counts = lidar_sweep(sim.ego[j], agents)
        filename = f"samples/{LIDAR}/{logfile}__{LIDAR}__{int(t_us[j])}.pcd.bin"
        lidar_records.append(
            tables.add(
                "sample_data",
                token=token(seed, "sample_data", index, LIDAR, j),
                sample_token=sample_tokens[k],
                ego_pose_token=ego_pose(LIDAR, j),
                calibrated_sensor_token=lidar_cs,
                timestamp=int(t_us[j]),
                fileformat="pcd",
                is_key_frame=True,
                height=0,
                width=0,
                filename=filename,
                prev="",
                next="",
            )
        )
        files.append((filename, ("pcd", points.tobytes())))
        for a, n_pts in zip(agents, counts):
            inst = token(seed, "instance", index, a.track_id)
            instance_category[inst] = a.category
            role = tracks[a.track_id].role if a.track_id in tracks else ""
            speed = math.hypot(a.vx or 0.0, a.vy or 0.0)
            attr = attribute_name(a.category, role, speed)
            by_instance.setdefault(inst, []).append(
                tables.add(
                    "sample_annotation",
                    token=token(seed, "sample_annotation", index, a.track_id, k),
                    sample_token=sample_tokens[k],
                    instance_token=inst,
                    visibility_token=visibility_token(a, sim.ego[j], camera),
                    attribute_tokens=[tables.attribute_token[attr]] if attr else [],
                    translation=[float(a.x), float(a.y), float(a.z)],
                    size=[float(a.width), float(a.length), float(a.height)],
                    rotation=yaw_quaternion(float(a.yaw)),
                    prev="",
                    next="",
                    num_lidar_pts=int(n_pts),
                    num_radar_pts=0,
                )
            )
    tables.linked("sample_data", lidar_records)
    for inst, anns in by_instance.items():
        tables.linked("sample_annotation", anns)
        tables.add(
            "instance",
            token=inst,
            category_token=tables.category_token[instance_category[inst]],
            nbr_annotations=len(anns),
            first_annotation_token=anns[0]["token"],
            last_annotation_token=anns[-1]["token"],
        )
    return files


def can_bus_pose(sim: SynthLog) -> list[dict]:
    """CAN bus `pose` messages at the simulation rate (the release logs 50 Hz): global position and
    wxyz orientation, ego-frame velocity, acceleration and angular velocity, measured at `utime`."""
    out = []
    for j in range(sim.n):
        x, y, z, yaw, vx, vy, ax, ay, yaw_rate = (float(v) for v in sim.ego[j])
        out.append(
            {
                "utime": int(sim.t_us[j]),
                "pos": [x, y, z],
                "orientation": yaw_quaternion(yaw),
                "vel": [vx, vy, 0.0],
                "accel": [ax, ay, 0.0],
                "rotation_rate": [0.0, 0.0, yaw_rate],
            }
        )
    return out


def can_bus_vehicle_monitor(sim: SynthLog) -> list[dict]:
    """CAN bus `vehicle_monitor` messages at 2 Hz, with the fields the world knows: speed in km/h
    (0.01 resolution), yaw rate in deg/s (0.1 resolution), turn signals (the world uses none)."""
    every = max(1, round(sim.hz / KEYFRAME_HZ))
    return [
        {
            "utime": int(sim.t_us[j]),
            "vehicle_speed": round(float(np.hypot(sim.ego[j, 4], sim.ego[j, 5])) * 3.6, 2),
            "yaw_rate": round(math.degrees(float(sim.ego[j, 8])), 1),
            "left_signal": 0,
            "right_signal": 0,
        }
        for j in range(0, sim.n, every)
    ]


def can_bus_meta(messages: dict[str, list[dict]]) -> dict:
    """The `meta` summary of each message type: count, frequency, time span and the statistics of
    every numeric field's values and of the differences of consecutive values."""
    out = {}
    for name, rows in messages.items():
        utime = np.array([m["utime"] for m in rows], dtype=np.int64)
        span = float(utime[-1] - utime[0]) / 1e6 if len(utime) > 1 else 0.0
        stats = {}
        for key in rows[0]:
            if key == "utime":
                continue
            values = np.array([m[key] for m in rows], dtype=np.float64)
            diffs = np.diff(values, axis=0) if len(values) > 1 else np.zeros_like(values[:1])

            def summary(a: np.ndarray) -> dict[str, list[float] | float]:
                return {
                    stat: np.round(getattr(np, stat)(a, axis=0), 6).tolist()
                    for stat in ("max", "mean", "min", "std")
                }

            stats[key] = {**summary(values), **{f"diff_{k}": v for k, v in summary(diffs).items()}}
        out[name] = {
            "message_count": len(rows),
            "message_freq": round((len(rows) - 1) / span, 3) if span > 0 else 0.0,
            "timespan": round(span, 3),
            "var_stats": stats,
        }
    return out


def write_can_bus(root: Path, scene: str, sim: SynthLog) -> None:
    """The scene's CAN bus expansion files, named as the devkit's NuScenesCanBus opens them."""
    messages = {"pose": can_bus_pose(sim), "vehicle_monitor": can_bus_vehicle_monitor(sim)}
    for name, rows in messages.items():
        dump_json(root / "can_bus" / f"{scene}_{name}.json", rows)
    dump_json(root / "can_bus" / f"{scene}_meta.json", can_bus_meta(messages))
    route = [[float(x), float(y)] for x, y in sim.road.centerline]
    dump_json(root / "can_bus" / f"{scene}_route.json", route)


def dump_json(path: Path, obj: object, indent: int | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=indent, ensure_ascii=False) + "\n", encoding="utf-8")


def road_layers(
    sim: SynthLog,
) -> tuple[Polygon, dict[str, tuple[Polygon, np.ndarray]], dict[str, np.ndarray]]:
    """One log's drivable area, lanes (polygon, centreline in travel direction), lane markings."""
    road = sim.road
    drivable = road.drivable_area()
    centre, heading = np.asarray(road.centerline), np.asarray(road.heading)
    lanes = {name: (poly, lane_centreline(poly, centre, heading)) for name, poly in road.lanes().items()}
    markings = {name: np.asarray(xy) for name, xy in road.lane_markings().items() if len(xy) >= 2}
    return drivable, lanes, markings


def write(
    out: Path,
    logs: int = 4,
    seconds: float = 20.0,
    seed: int = 0,
    *,
    scenarios: str = "",
    image_size: tuple[int, int] = IMAGE_SIZE,
    workers: int = 1,
    progress: Progress | None = None,
) -> None:
    """Write `logs` simulated logs of `seconds` each as a nuScenes v1.0-mini release under `out`.

    The corpus is built in a temporary sibling folder and renamed into place, replacing any
    previous `out`, so a failure leaves nothing half-written behind.
    `scenarios`: the world's scenario families, e.g. 'light,pedestrian' or 'all' (none by default;
    dawn_data.synth.scenarios). `workers`: processes rendering the logs' images (the same files
    whatever the number); `progress(done, total)` is called as logs finish.
    """
    if logs < 1 or seconds <= 0:
        raise ValueError(f"need at least one log of positive length, got logs={logs}, seconds={seconds}")
    out = Path(out)
    with staged_folder(out) as tmp:
        _write_corpus(tmp, logs, seconds, seed, image_size, scenarios, workers, progress)


def write_jpegs(sim: SynthLog, camera: Camera, images: list[tuple[int, Path]]) -> None:
    """Render and write one log's camera images: (simulation step, file) pairs."""
    for step, path in images:
        path.write_bytes(render.jpeg(render.render(sim, step, camera), JPEG_QUALITY))


def _write_corpus(
    root: Path,
    logs: int,
    seconds: float,
    seed: int,
    image_size: tuple[int, int],
    scenarios: str = "",
    workers: int = 1,
    progress: Progress | None = None,
) -> None:
    tables = Tables(seed)
    expansion = MapExpansion(seed)
    names = scene_names(logs)
    camera = render.front_camera(*image_size, name=CAMERA)
    sims = [simulate_log(seed, i, seconds=seconds, scenarios=scenarios) for i in range(logs)]
    location = map_location(sims[0].map_location if sims else None)
    drivable_all: list[Polygon] = []
    jpegs = []
    for i, (sim, scene) in enumerate(zip(sims, names)):
        files = add_log(tables, sim, i, scene, location, camera)
        images = []
        for rel, (kind, payload) in files:
            path = root / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            if kind == "jpg":
                images.append((payload, path))
            else:
                path.write_bytes(payload)
        jpegs.append((sim, camera, images))
        drivable, lanes, markings = road_layers(sim)
        expansion.add_road(drivable, lanes, markings)
        drivable_all.extend(polygons_of(drivable))
        write_can_bus(root, scene, sim)
    map_logs(write_jpegs, jpegs, workers, progress)

    # The devkit's map masks put the global origin at the bottom-left pixel: the canvas spans
    # from (0, 0) to beyond every road.
    union = unary_union(drivable_all) if drivable_all else Polygon()
    _, _, max_x, max_y = union.bounds if not union.is_empty else (0.0, 0.0, 100.0, 100.0)
    canvas = (math.ceil(max_x / 10.0 + 1) * 10.0, math.ceil(max_y / 10.0 + 1) * 10.0)
    map_token = token(seed, "map", location)
    mask_rel = f"maps/{map_token}.png"
    (root / "maps").mkdir(parents=True, exist_ok=True)
    write_mask_png(root / mask_rel, drivable_all, canvas)
    tables.add(
        "map",
        category="semantic_prior",
        token=map_token,
        filename=mask_rel,
        log_tokens=[r["token"] for r in tables.rows["log"]],
    )
    dump_json(root / "maps" / "expansion" / f"{location}.json", expansion.to_json(canvas))
    for name, rows in tables.rows.items():
        dump_json(root / VERSION / f"{name}.json", rows, indent=1)  # the release's tables are indented
