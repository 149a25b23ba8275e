"""The procedural world written as a NAVSIM / OpenScene corpus.

Layout, as the NAVSIM devkit expects it under its OPENSCENE_DATA_ROOT and NUPLAN_MAPS_ROOT:

    navsim_logs/SPLIT/LOG.pkl                 pickled list of 2 Hz frame dicts (OpenScene metadata)
    sensor_blobs/SPLIT/LOG/CAM_*/TOKEN.jpg    the eight cameras of every frame
    maps/LOCATION/9.17.1937/map.gpkg          nuPlan-style GeoPackage with the road polygons

SPLIT is `trainval` for most logs and `test` for the last quarter (or the last `test_logs`).
Frame dicts carry the fields of real OpenScene logs: ego pose (translation + wxyz quaternion, 4x4
matrices), ego-frame dynamics, the one-hot driving command (left, forward, right, unknown), camera calibration
relative to the lidar, and 3D boxes in the ego frame. The synthetic world records no point
clouds: `lidar_path` names where the merged point cloud would be, no file is written there.

Everything is a function of (seed, log index): the same seed gives byte-identical files.
"""

from __future__ import annotations

import hashlib
import pickle
import sqlite3
import struct
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import shapely

from dawn_data.commands import commands_from_path
from dawn_data.geometry import quaternion_wxyz_to_matrix, transform_matrix, yaw_matrix, yaw_to_quaternion_wxyz
from dawn_data.records import Agent, Camera
from dawn_data.staging import staged_folder
from dawn_data.synth import render
from dawn_data.synth.parallel import Progress, map_logs
from dawn_data.synth.scenarios import CROSSING_WIDTH
from dawn_data.synth.world import MAX_SPEED, SynthLog, simulate_log

CAMERAS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
FRONT_SIZE = (960, 540)  # W x H of CAM_F0; half of nuPlan's 1920x1080, same aspect
SIDE_SIZE = (320, 180)  # the seven other cameras: real files a reader can open, kept small
HFOV_DEG = 70.0
JPEG_QUALITY = 90
SIM_HZ = 10.0
FRAME_STRIDE = 5  # OpenScene keyframes are 2 Hz: every 5th step of the 10 Hz simulation
LIDAR_HZ = 20  # nuPlan's lidar rate; log names count lidar sweeps
TEST_FRACTION = 0.25
MAP_VERSION = "9.17.1937"
VEHICLE_PREFIX = "veh"

# Camera headings about the ego z axis (deg, counter-clockwise) and mounting points (ego x, y in m;
# all at CAM_F0's height): with CAM_F0, where the renderer's front camera sits, a ring of eight
# cameras like nuPlan's rig.
CAMERA_RIG = {
    "CAM_L0": (55.0, (0.9, 0.45)),
    "CAM_L1": (95.0, (0.0, 0.85)),
    "CAM_L2": (145.0, (-1.0, 0.75)),
    "CAM_R0": (-55.0, (0.9, -0.45)),
    "CAM_R1": (-95.0, (0.0, -0.85)),
    "CAM_R2": (-145.0, (-1.0, -0.75)),
    "CAM_B0": (180.0, (-1.9, 0.0)),
}
# Merged point cloud frame -> ego frame (nuPlan's lidar sits on the roof, axes aligned with the ego).
LIDAR_TRANSLATION = np.array([0.6, 0.0, 1.95])
LIDAR_ROTATION = [1.0, 0.0, 0.0, 0.0]  # wxyz

# nuScenes categories of the world -> nuPlan's tracked object types (what OpenScene gt_names holds)
NUPLAN_CATEGORY = {
    "vehicle.car": "vehicle",
    "vehicle.truck": "vehicle",
    "vehicle.bus.rigid": "vehicle",
    "vehicle.bus.bendy": "vehicle",
    "vehicle.construction": "vehicle",
    "vehicle.emergency.ambulance": "vehicle",
    "vehicle.emergency.police": "vehicle",
    "vehicle.trailer": "vehicle",
    "vehicle.bicycle": "bicycle",
    "vehicle.motorcycle": "bicycle",
    "movable_object.trafficcone": "traffic_cone",
    "movable_object.barrier": "barrier",
}
PEDESTRIAN_PREFIX = "human.pedestrian"

# GeoPackage constants (OGC 12-128r18)
GPKG_APPLICATION_ID = 0x47504B47  # "GPKG"
GPKG_USER_VERSION = 10200
SRS_ID = -1  # the synthetic world's metric frame: GeoPackage's "undefined Cartesian" SRS


def token(seed: int, *key: object) -> str:
    """A 16-hex token like nuPlan's, deterministic for (seed, key)."""
    text = "/".join(str(k) for k in ("dawn-synth-navsim", seed, *key))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def split_of(index: int, logs: int, test_logs: int | None = None) -> str:
    """`trainval` or `test`: the last `test_logs` logs are test, by default the last ~25 % (at least one
    when logs >= 2). Which logs a corpus holds does not depend on it: log i is the same whatever the split."""
    n_test = (0 if logs < 2 else max(1, round(logs * TEST_FRACTION))) if test_logs is None else test_logs
    return "test" if index >= logs - n_test else "trainval"


def parse_test_logs(value: int | str | None, logs: int) -> int | None:
    """The `test_logs` writer option (a string from the command line) as a count of logs, checked."""
    if value is None:
        return None
    try:
        n = int(value)
    except ValueError:
        raise ValueError(f"test_logs must be a whole number, got {value!r}") from None
    if not 0 <= n < logs:
        raise ValueError(f"test_logs must leave at least one of the {logs} logs for training, got {n}")
    return n


def log_name(log: SynthLog, seed: int, frames: int) -> str:
    """OpenScene log name: capture start (UTC), vehicle, first and last lidar sweep index."""
    start = datetime.fromtimestamp(int(log.t_us[0]) / 1e6, tz=timezone.utc).strftime("%Y.%m.%d.%H.%M.%S")
    rng = np.random.default_rng([0x4E41_5653, seed, log.index])
    vehicle = int(rng.integers(12, 50))
    first = int(rng.integers(0, 9000))
    last = first + (frames - 1) * FRAME_STRIDE * LIDAR_HZ // int(SIM_HZ)
    return f"{start}_{VEHICLE_PREFIX}-{vehicle:02d}_{first:05d}_{last:05d}"


def nuplan_category(category: str) -> str:
    if category.startswith(PEDESTRIAN_PREFIX):
        return "pedestrian"
    return NUPLAN_CATEGORY.get(category, "generic_object")


# ---------------------------------------------------------------------------------------------
# Sensor mounting


def lidar2ego() -> np.ndarray:
    return transform_matrix(quaternion_wxyz_to_matrix(LIDAR_ROTATION), LIDAR_TRANSLATION)


def camera_rig() -> dict[str, Camera]:
    """The eight cameras at their source resolution, camera -> ego transforms included."""
    front = render.front_camera(*FRONT_SIZE, hfov_deg=HFOV_DEG, name="CAM_F0")
    height = float(front.sensor2ego[2, 3])
    rig = {"CAM_F0": front}
    for name in CAMERAS[1:]:
        yaw_deg, (x, y) = CAMERA_RIG[name]
        rig[name] = render.camera(
            *SIDE_SIZE, hfov_deg=HFOV_DEG, name=name, yaw_deg=yaw_deg, translation=(x, y, height)
        )
    return rig


# ---------------------------------------------------------------------------------------------
# Frame dicts


def annotations(
    agents: list[Agent],
    ego_t: np.ndarray,
    ego_R: np.ndarray,
    ego_yaw: float,
    l2e_R: np.ndarray,
    seed: int,
    name: str,
    k: int,
) -> dict:
    """OpenScene `anns`: boxes in the ego frame, velocities in the lidar frame."""
    n = len(agents)
    centres = np.array([[a.x, a.y, a.z] for a in agents], dtype=np.float64).reshape(n, 3)
    dims = np.array([[a.length, a.width, a.height] for a in agents], dtype=np.float64).reshape(n, 3)
    yaws = np.array([a.yaw for a in agents], dtype=np.float64).reshape(n, 1) - ego_yaw
    vel = np.array([[a.vx or 0.0, a.vy or 0.0, 0.0] for a in agents], dtype=np.float64).reshape(n, 3)
    local = (centres - ego_t) @ ego_R  # rows: R^T (c - t)
    vel_lidar = vel @ ego_R @ l2e_R  # rows: R_l2e^T R_e2g^T v
    return {
        "gt_boxes": np.concatenate([local, dims, yaws], axis=1),  # (N, 7) x, y, z, l, w, h, yaw
        "gt_names": np.array([nuplan_category(a.category) for a in agents], dtype=str).reshape(n),
        "gt_velocity_3d": vel_lidar,  # (N, 3)
        "instance_tokens": [token(seed, name, "box", a.track_id, k) for a in agents],
        "track_tokens": [a.track_id for a in agents],
    }


def frame_dicts(
    log: SynthLog,
    seed: int,
    name: str,
    rig: dict[str, Camera],
    roadblock_ids: list[str],
    connector_ids: list[int] | None = None,
) -> list[dict]:
    """The 2 Hz OpenScene frame dicts of one log (images are written separately).

    `traffic_lights` lists (lane connector fid, is_red) for each of the log's signals, as OpenScene
    does (amber reads as not red: the format has no third state); `connector_ids` are the fids of
    the log's signals in the map. A scenario corpus adds keys the devkit ignores: `scenario_type`,
    the family in play at the frame (dawn_data.synth.scenarios), and `traffic_light_phases`, the
    phase each light shows beyond red / not red [(lane connector fid, green | flashing | amber | red)].
    """
    connector_ids = connector_ids or []
    steps = np.arange(0, log.n, FRAME_STRIDE)
    ego = log.ego[steps]  # (F, 9)
    t_us = log.t_us[steps]
    command = commands_from_path(t_us, ego[:, 0], ego[:, 1], ego[:, 3])
    tokens = [token(seed, name, "lidar_pc", k) for k in range(len(steps))]
    scene_token = token(seed, name, "scene")
    L2E = lidar2ego()
    out = []
    for k, i in enumerate(steps):
        x, y, z, yaw, vx, vy, ax, ay, yaw_rate = (float(v) for v in ego[k])
        q = yaw_to_quaternion_wxyz(yaw)
        E2G = transform_matrix(yaw_matrix(yaw), [x, y, z])
        one_hot = np.zeros(4, dtype=np.int64)
        one_hot[int(command[k])] = 1
        cams = {}
        for cam_name, cam in rig.items():
            S2L = np.linalg.inv(L2E) @ cam.sensor2ego
            cams[cam_name] = {
                "data_path": f"{name}/{cam_name}/{token(seed, name, cam_name, k)}.jpg",
                "sensor2lidar_rotation": S2L[:3, :3].copy(),
                "sensor2lidar_translation": S2L[:3, 3].copy(),
                "cam_intrinsic": cam.intrinsics.copy(),
                "distortion": np.zeros(5),  # the renderer is an ideal pinhole
            }
        can_bus = np.array([x, y, z, *q, ax, ay, 0.0, vx, vy, 0.0, 0.0, 0.0, yaw_rate, 0.0, 0.0])
        info = {
            "token": tokens[k],
            "frame_idx": k,
            "timestamp": int(t_us[k]),
            "log_name": name,
            "log_token": token(seed, name, "log"),
            "scene_name": f"log-{log.index:04d}-scene-0001",
            "scene_token": scene_token,
            "map_location": log.map_location,
            "roadblock_ids": list(roadblock_ids),
            "vehicle_name": name.split("_")[1],
            "can_bus": can_bus,
            "lidar_path": f"{name}/MergedPointCloud/{tokens[k]}.pcd",
            "lidar2ego_translation": L2E[:3, 3].copy(),
            "lidar2ego_rotation": list(LIDAR_ROTATION),
            "ego2global_translation": np.array([x, y, z]),
            "ego2global_rotation": q,
            "ego_dynamic_state": [vx, vy, ax, ay],
            "traffic_lights": [
                (fid, bool(sig.states[i] == "red")) for fid, sig in zip(connector_ids, log.signals)
            ],
            "traffic_light_phases": [
                (fid, str(sig.states[i])) for fid, sig in zip(connector_ids, log.signals)
            ],
            "driving_command": one_hot,
            "cams": cams,
            "sample_prev": tokens[k - 1] if k > 0 else None,
            "sample_next": tokens[k + 1] if k + 1 < len(steps) else None,
            "ego2global": E2G,
            "lidar2ego": L2E.copy(),
            "lidar2global": E2G @ L2E,
            "anns": annotations(
                log.agents_at(int(i)), E2G[:3, 3], E2G[:3, :3], yaw, L2E[:3, :3], seed, name, k
            ),
        }
        if log.families is not None:
            info["scenario_type"] = str(log.families[i])
        out.append(info)
    return out


def write_images(log: SynthLog, frames: list[dict], rig: dict[str, Camera], blobs: Path) -> None:
    for k, info in enumerate(frames):
        for cam_name, cam in rig.items():
            path = blobs / info["cams"][cam_name]["data_path"]
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(render.jpeg(render.render(log, k * FRAME_STRIDE, cam), JPEG_QUALITY))


# ---------------------------------------------------------------------------------------------
# GeoPackage


def gpkg_geometry(geom: shapely.Geometry, srs_id: int = SRS_ID) -> bytes:
    """GeoPackage binary: 'GP' header (version 0, little-endian, xy envelope) + ISO WKB."""
    minx, miny, maxx, maxy = geom.bounds
    flags = 0b0000_0011  # bit 0: little-endian header; bits 1-3 = 1: envelope [minx, maxx, miny, maxy]
    header = b"GP" + bytes([0, flags]) + struct.pack("<i4d", srs_id, minx, maxx, miny, maxy)
    return header + shapely.to_wkb(geom, byte_order=1, output_dimension=2)


# nuPlan layer name -> (geometry type, extra columns DDL); column names follow nuPlan's maps.
GPKG_LAYERS = {
    "lanes_polygons": (
        "POLYGON",
        '"lane_group_fid" INTEGER, "lane_fid" INTEGER, "lane_index" MEDIUMINT, "name" TEXT(256), '
        '"speed_limit_mps" REAL',
    ),
    "lane_groups_polygons": ("POLYGON", '"creator_id" TEXT(256)'),
    "generic_drivable_areas": ("POLYGON", '"creator_id" TEXT(256)'),
    "baseline_paths": ("LINESTRING", '"path_type_fid" INTEGER, "lane_fid" INTEGER'),
}
# Layers written only when the corpus has rows for them (scenario corpora): a plain corpus's map
# stays what it always was. A signalised stop line is a lane connector starting at the line, the
# way nuPlan controls its traffic lights; frames report `traffic_lights` by the connector's fid.
OPTIONAL_LAYERS = {
    "lane_connectors": ("LINESTRING", '"exit_lane_fid" INTEGER, "entry_lane_fid" INTEGER'),
    "crosswalks": ("POLYGON", '"creator_id" TEXT(256)'),
}
LANE_CONNECTOR_M = 10.0  # length of the controlled stretch past a stop line

_SRS_ROWS = (
    (
        "Undefined cartesian SRS",
        -1,
        "NONE",
        -1,
        "undefined",
        "undefined cartesian coordinate reference system",
    ),
    (
        "Undefined geographic SRS",
        0,
        "NONE",
        0,
        "undefined",
        "undefined geographic coordinate reference system",
    ),
    (
        "WGS 84 geodetic",
        4326,
        "EPSG",
        4326,
        'GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],'
        'AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],'
        'UNIT["degree",0.0174532925199433,AUTHORITY["EPSG","9122"]],AUTHORITY["EPSG","4326"]]',
        "longitude/latitude coordinates in decimal degrees on the WGS 84 spheroid",
    ),
)


def road_features(logs: list[SynthLog]) -> dict[str, list[dict]]:
    """Rows per nuPlan layer for the roads of `logs`: fids are 1-based and follow log order.

    Each road is two lane groups (nuPlan roadblocks), one per direction, each holding one lane;
    the generic drivable area covers both lanes and the paved shoulders.
    """
    rows: dict[str, list[dict]] = {name: [] for name in GPKG_LAYERS}
    connectors: list[dict] = []
    crosswalks: list[dict] = []
    for log in logs:
        lanes = log.road.lanes()
        markings = log.road.lane_markings()
        for lane_key in ("ego_lane", "oncoming_lane"):
            fid = len(rows["lanes_polygons"]) + 1
            group = len(rows["lane_groups_polygons"]) + 1
            rows["lane_groups_polygons"].append(
                {"fid": group, "geom": lanes[lane_key], "creator_id": log.name}
            )
            rows["lanes_polygons"].append(
                {
                    "fid": fid,
                    "geom": lanes[lane_key],
                    "lane_group_fid": group,
                    "lane_fid": fid,
                    "lane_index": 0,
                    "name": f"{log.name}/{lane_key}",
                    "speed_limit_mps": MAX_SPEED,
                }
            )
            centre = 0.5 * (
                markings["center"] + markings["right_edge" if lane_key == "ego_lane" else "left_edge"]
            )
            if lane_key == "oncoming_lane":
                centre = centre[::-1]  # baseline paths run in the driving direction
            rows["baseline_paths"].append(
                {"fid": fid, "geom": shapely.LineString(centre), "path_type_fid": 0, "lane_fid": fid}
            )
        rows["generic_drivable_areas"].append(
            {
                "fid": len(rows["generic_drivable_areas"]) + 1,
                "geom": log.road.drivable_area(),
                "creator_id": log.name,
            }
        )
        ego_lane = len(rows["lanes_polygons"]) - 1  # the fid of this road's ego lane
        for sig in log.signals:
            s = np.linspace(sig.s_line, sig.s_line + LANE_CONNECTOR_M, 11)
            path = log.road.point(s, -log.road.lane_width / 2)
            connectors.append(
                {
                    "fid": len(connectors) + 1,
                    "geom": shapely.LineString(path),
                    "exit_lane_fid": ego_lane,
                    "entry_lane_fid": ego_lane,
                }
            )
        for cr in log.crossings:  # the zebra across both lanes
            s = np.linspace(cr.s - CROSSING_WIDTH / 2, cr.s + CROSSING_WIDTH / 2, 5)
            hw = log.road.lane_width
            ring = np.vstack([log.road.point(s, -hw), log.road.point(s[::-1], hw)])
            crosswalks.append(
                {"fid": len(crosswalks) + 1, "geom": shapely.Polygon(ring), "creator_id": log.name}
            )
    if connectors:
        rows["lane_connectors"] = connectors
    if crosswalks:
        rows["crosswalks"] = crosswalks
    return rows


def lane_connector_ids(logs: list[SynthLog]) -> list[list[int]]:
    """Per log (in `road_features` order), the lane connector fid of each of its signals."""
    out, fid = [], 0
    for log in logs:
        out.append(list(range(fid + 1, fid + 1 + len(log.signals))))
        fid += len(log.signals)
    return out


def ego_roadblock_ids(log_position: int) -> list[str]:
    """Route of log number `log_position` (in `road_features` order): its ego lane's lane group."""
    return [str(2 * log_position + 1)]


def write_gpkg(path: Path, rows: dict[str, list[dict]], last_change: str) -> None:
    """A GeoPackage with one feature table per layer, written with the stdlib sqlite3 only."""
    path.parent.mkdir(parents=True, exist_ok=True)
    con = sqlite3.connect(path)
    try:
        con.execute(f"PRAGMA application_id = {GPKG_APPLICATION_ID}")
        con.execute(f"PRAGMA user_version = {GPKG_USER_VERSION}")
        con.execute(
            "CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER NOT NULL PRIMARY KEY, "
            "organization TEXT NOT NULL, organization_coordsys_id INTEGER NOT NULL, "
            "definition TEXT NOT NULL, description TEXT)"
        )
        con.executemany("INSERT INTO gpkg_spatial_ref_sys VALUES (?, ?, ?, ?, ?, ?)", _SRS_ROWS)
        con.execute(
            "CREATE TABLE gpkg_contents (table_name TEXT NOT NULL PRIMARY KEY, data_type TEXT NOT NULL, "
            "identifier TEXT UNIQUE, description TEXT DEFAULT '', "
            "last_change DATETIME NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ','now')), "
            "min_x DOUBLE, min_y DOUBLE, max_x DOUBLE, max_y DOUBLE, srs_id INTEGER, "
            "CONSTRAINT fk_gc_r_srs_id FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys(srs_id))"
        )
        con.execute(
            "CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT NULL, "
            "geometry_type_name TEXT NOT NULL, srs_id INTEGER NOT NULL, "
            "z TINYINT NOT NULL, m TINYINT NOT NULL, "
            "CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name), "
            "CONSTRAINT uk_gc_table_name UNIQUE (table_name), "
            "CONSTRAINT fk_gc_tn FOREIGN KEY (table_name) REFERENCES gpkg_contents(table_name), "
            "CONSTRAINT fk_gc_srs FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys (srs_id))"
        )
        layers = {**GPKG_LAYERS, **{k: v for k, v in OPTIONAL_LAYERS.items() if rows.get(k)}}
        for layer, (geom_type, columns) in layers.items():
            features = rows.get(layer, [])
            con.execute(
                f'CREATE TABLE "{layer}" ("fid" INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, '
                f'"geom" {geom_type}, {columns})'
            )
            if features:
                names = list(features[0])
                placeholders = ", ".join("?" for _ in names)
                quoted = ", ".join(f'"{n}"' for n in names)
                con.executemany(
                    f'INSERT INTO "{layer}" ({quoted}) VALUES ({placeholders})',
                    [[gpkg_geometry(f[n]) if n == "geom" else f[n] for n in names] for f in features],
                )
                bounds = np.array([f["geom"].bounds for f in features])
                extent = (bounds[:, 0].min(), bounds[:, 1].min(), bounds[:, 2].max(), bounds[:, 3].max())
            else:
                extent = (None, None, None, None)
            con.execute(
                "INSERT INTO gpkg_contents VALUES (?, 'features', ?, ?, ?, ?, ?, ?, ?, ?)",
                (layer, layer, f"nuPlan map layer {layer}", last_change, *extent, SRS_ID),
            )
            con.execute(
                "INSERT INTO gpkg_geometry_columns VALUES (?, 'geom', ?, ?, 0, 0)", (layer, geom_type, SRS_ID)
            )
        con.commit()
    finally:
        con.close()


# ---------------------------------------------------------------------------------------------
# The corpus


def write(
    out: Path,
    logs: int = 4,
    seconds: float = 20.0,
    seed: int = 0,
    scenarios: str = "",
    test_logs: int | str | None = None,
    *,
    workers: int = 1,
    progress: Progress | None = None,
) -> None:
    """Write `logs` synthetic logs of `seconds` each as a NAVSIM / OpenScene corpus at `out`.

    `scenarios`: the world's scenario families, e.g. 'light,pedestrian' or 'all' (none by default).
    `test_logs`: how many of the last logs go to the `test` split (default: a quarter), so that a
    larger held-out set leaves the training logs as they were.
    `workers`: processes rendering the logs' images (the same files whatever the number);
    `progress(done, total)` is called as logs finish.

    The corpus is built in a temporary sibling folder and renamed into place, replacing any
    previous corpus there; a failure leaves nothing behind.
    """
    if logs < 1:
        raise ValueError(f"logs must be at least 1, got {logs}")
    n_test = parse_test_logs(test_logs, logs)
    out = Path(out)
    with staged_folder(out) as tmp:
        _write_corpus(tmp, logs, seconds, seed, scenarios, workers, progress, n_test)


def _write_corpus(
    root: Path,
    logs: int,
    seconds: float,
    seed: int,
    scenarios: str = "",
    workers: int = 1,
    progress: Progress | None = None,
    test_logs: int | None = None,
) -> None:
    sims = [simulate_log(seed, i, seconds, SIM_HZ, scenarios) for i in range(logs)]
    rig = camera_rig()
    by_location: dict[str, list[int]] = {}
    for i, log in enumerate(sims):
        by_location.setdefault(log.map_location, []).append(i)
    images = []
    for i, log in enumerate(sims):
        split = split_of(i, logs, test_logs)
        frames_count = len(range(0, log.n, FRAME_STRIDE))
        name = log_name(log, seed, frames_count)
        members = by_location[log.map_location]
        position = members.index(i)
        connectors = lane_connector_ids([sims[j] for j in members])[position]
        frames = frame_dicts(log, seed, name, rig, ego_roadblock_ids(position), connectors)
        images.append((log, frames, rig, root / "sensor_blobs" / split))
        pkl = root / "navsim_logs" / split / f"{name}.pkl"
        pkl.parent.mkdir(parents=True, exist_ok=True)
        with open(pkl, "wb") as f:
            pickle.dump(frames, f, protocol=pickle.HIGHEST_PROTOCOL)
    map_logs(write_images, images, workers, progress)
    for location, members in sorted(by_location.items()):
        first = datetime.fromtimestamp(int(sims[members[0]].t_us[0]) / 1e6, tz=timezone.utc)
        write_gpkg(
            root / "maps" / location / MAP_VERSION / "map.gpkg",
            road_features([sims[i] for i in members]),
            first.strftime("%Y-%m-%dT%H:%M:%S.000Z"),
        )
