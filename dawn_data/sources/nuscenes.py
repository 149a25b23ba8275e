"""nuScenes, read through the official devkit (`nuscenes-devkit`).

One log = one scene; one frame = one keyframe (sample, 2 Hz) of the chosen camera. The devkit
database is loaded once per process and shared by every `NuScenesSource` on the same root and
version, because loading the trainval tables takes tens of seconds and gigabytes of memory. For
the same reason the converter reads the logs in its own process (`read_in_parent`) and hands the
records to its workers, which then never load the tables: a record's images are JPEG paths and
its map layers are already clipped, so it pickles small and needs no devkit to convert.

Ego dynamics are what was known at the keyframe's time. Where the corpus has the CAN bus
expansion, velocity, acceleration and yaw rate are its latest `pose` message at or before the
keyframe (`nuscenes_can`); otherwise (and for a frame the CAN bus does not cover) they are causal
derivatives of the ego poses of every sample_data of the scene (cameras, lidar, radars and their
sweeps: 12-20 Hz per sensor), using no pose after the keyframe. Agent velocities are backward
differences to the instance's previous annotation. The driving command follows the nuScenes
planning convention (ST-P3, UniAD): it is derived from the recorded future path (`commands`), the
one column of this source that looks ahead.
"""

from __future__ import annotations

import json
import math
from functools import lru_cache
from pathlib import Path

import numpy as np

from dawn_data.commands import commands_from_path
from dawn_data.errors import DawnDataError
from dawn_data.geometry import quaternion_wxyz_to_matrix, quaternion_wxyz_yaw
from dawn_data.jpeg import jpeg_loader
from dawn_data.kinematics import causal_ego_dynamics, seconds
from dawn_data.records import Agent, Camera, FrameRecord, LogRecord, MapLayer
from dawn_data.sources.base import Source
from dawn_data.sources.nuscenes_can import scene_pose_messages

TABLES = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)
# Used when a root holds several versions and none is asked for: the full release first.
VERSION_PREFERENCE = ("v1.0-trainval", "v1.0-mini", "v1.0-test")
MAP_BUFFER_M = 100.0
POSE_MIN_STEP_S = 0.02  # ego poses of different sensors closer than this are not differenced
AGENT_MAX_GAP_US = 1_500_000  # as the devkit's box_velocity: older annotations give no velocity
DYNAMICS = ("vx", "vy", "ax", "ay", "yaw_rate")


def detect_version(root: Path) -> str:
    """The `v1.0-*` table folder under `root` (see VERSION_PREFERENCE when there are several)."""
    found = sorted(p.name for p in root.glob("v1.0-*") if p.is_dir()) if root.is_dir() else []
    if not found:
        raise DawnDataError(root, "no nuScenes table folder (v1.0-*) found")
    for name in VERSION_PREFERENCE:
        if name in found:
            return name
    if len(found) > 1:
        raise DawnDataError(root, f"several nuScenes versions ({', '.join(found)}): pass version=")
    return found[0]


def _checked_devkit_class() -> type:
    """The devkit's NuScenes with table loading that reports the offending file."""
    try:
        from nuscenes.nuscenes import NuScenes
    except ImportError:
        raise DawnDataError(
            None, "reading nuScenes needs nuscenes-devkit: install dawn-toolkit[nuscenes]"
        ) from None

    class CheckedNuScenes(NuScenes):
        def __load_table__(self, table_name: str) -> list[dict]:
            path = Path(self.table_root) / f"{table_name}.json"
            try:
                with open(path, encoding="utf-8") as f:
                    table = json.load(f)
            except FileNotFoundError:
                raise DawnDataError(path, "nuScenes table is missing") from None
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise DawnDataError(path, f"nuScenes table is not valid JSON ({e})") from None
            if not isinstance(table, list) or not all(isinstance(r, dict) and "token" in r for r in table):
                raise DawnDataError(path, "nuScenes table must be a JSON list of records with a 'token'")
            if table_name == "map":
                # The devkit asserts on a missing mask; name the PNG instead.
                for record in table:
                    mask = Path(self.dataroot) / str(record.get("filename", ""))
                    if not mask.is_file():
                        raise DawnDataError(mask, "map mask PNG named in map.json is missing")
            return table

    return CheckedNuScenes


@lru_cache(maxsize=4)
def load_devkit(root: str, version: str):  # -> nuscenes.nuscenes.NuScenes
    """The devkit database for (root, version), loaded once per process."""
    table_root = Path(root) / version
    if not table_root.is_dir():
        raise DawnDataError(table_root, "nuScenes table folder not found")
    try:
        return _checked_devkit_class()(version=version, dataroot=root, verbose=False)
    except DawnDataError:
        raise
    except KeyError as e:
        raise DawnDataError(
            table_root, f"nuScenes tables are inconsistent: unknown token or field {e}"
        ) from None
    except (AssertionError, TypeError, ValueError) as e:
        raise DawnDataError(table_root, f"nuScenes tables do not load: {e}") from None


@lru_cache(maxsize=4)
def _sample_data_of_samples(root: str, version: str) -> dict[str, list[dict]]:
    """sample token -> every sample_data (all sensors, keyframes and sweeps) that belongs to it."""
    out: dict[str, list[dict]] = {}
    for sd in load_devkit(root, version).sample_data:
        out.setdefault(sd["sample_token"], []).append(sd)
    return out


def load_map(root: str, location: str):  # -> NuScenesMap | None
    """The map expansion of `location`, or None where the root has none for it."""
    from nuscenes.map_expansion.map_api import NuScenesMap, locations

    path = Path(root) / "maps" / "expansion" / f"{location}.json"
    if location not in locations or not path.is_file():
        return None
    try:
        return NuScenesMap(dataroot=root, map_name=location)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DawnDataError(path, f"map expansion is not valid JSON ({e})") from None
    except KeyError as e:
        raise DawnDataError(path, f"map expansion lacks layer or field {e}") from None
    except Exception as e:  # the devkit raises a bare Exception for outdated map versions
        raise DawnDataError(path, f"map expansion does not load: {e}") from None


class MapPolygons:
    """The drivable_area and lane polygons of one location's map expansion, with an R-tree.

    What the devkit's get_records_in_patch + extract_polygon give for a region, found by an
    R-tree query instead of a scan that rebuilds every record's polygon for every log. Polygons
    keep the devkit's order (records in layer order, a record's polygons in token order);
    invalid ones are repaired with buffer(0) once.
    """

    LAYERS = ("drivable_area", "lane")

    def __init__(self, nmap) -> None:  # nmap: NuScenesMap
        from shapely import STRtree

        self.polygons: dict[str, list] = {}
        self.trees: dict[str, STRtree] = {}
        for layer in self.LAYERS:
            polygons = []
            for record in getattr(nmap, layer):
                tokens = record["polygon_tokens"] if layer == "drivable_area" else [record["polygon_token"]]
                for token in tokens:
                    polygon = nmap.extract_polygon(token)
                    polygons.append(polygon if polygon.is_valid else polygon.buffer(0))
            self.polygons[layer] = polygons
            self.trees[layer] = STRtree(polygons)

    def clipped(self, region) -> list[MapLayer]:
        """Each layer's polygons intersecting `region`, clipped to it, as WKB (empty layers left out)."""
        layers = []
        for layer in self.LAYERS:
            hits = sorted(int(i) for i in self.trees[layer].query(region, predicate="intersects"))
            wkb = []
            for i in hits:
                clipped = self.polygons[layer][i].intersection(region)
                if not clipped.is_empty and clipped.area > 0:
                    wkb.append(clipped.wkb)
            if wkb:
                layers.append(MapLayer(layer=layer, wkb=wkb))
        return layers


@lru_cache(maxsize=8)
def map_polygons(root: str, location: str) -> MapPolygons | None:
    """The polygon index of `location`'s map expansion (the devkit map itself is not kept)."""
    nmap = load_map(root, location)
    return None if nmap is None else MapPolygons(nmap)


@lru_cache(maxsize=1)
def _official_splits() -> dict[str, str]:
    from nuscenes.utils.splits import create_splits_scenes

    lists = create_splits_scenes()
    return {scene: split for split in ("train", "val", "test") for scene in lists[split]}


def official_split(scene_name: str) -> str:
    """train / val / test from the devkit's official scene lists; unlisted scenes count as train."""
    return _official_splits().get(scene_name, "train")


class NuScenesSource(Source):
    """Scenes of a nuScenes release (or of the synthetic corpus written in its format)."""

    name = "nuscenes"

    OPTIONS = ("version", "camera")
    read_in_parent = True  # the tables load once, in the converter's process (module docstring)

    def __init__(self, root: Path, version: str | None = None, camera: str = "CAM_FRONT", **options: object):
        super().__init__(root, **options)
        self.version = version or detect_version(self.root)
        self.camera = camera
        self._resolved = str(self.root.resolve())

    @property
    def nusc(self):  # -> NuScenes
        return load_devkit(self._resolved, self.version)

    def list_logs(self) -> list[str]:
        return sorted(scene["name"] for scene in self.nusc.scene)

    def _scene(self, name: str) -> dict:
        for scene in self.nusc.scene:
            if scene["name"] == name:
                return scene
        raise DawnDataError(self.root / self.version / "scene.json", f"no scene named {name!r}")

    def _keyframes(self, scene: dict) -> list[dict]:
        """The camera's keyframe sample_data of a scene, in time order."""
        nusc, out, token = self.nusc, [], scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            if self.camera not in sample["data"]:
                raise DawnDataError(
                    self.root / self.version / "sample_data.json",
                    f"sample {token} of {scene['name']} has no {self.camera} keyframe",
                )
            out.append(nusc.get("sample_data", sample["data"][self.camera]))
            token = sample["next"]
        return out

    def _camera(self, sd: dict) -> Camera:
        cs = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        sensor2ego = np.eye(4)
        sensor2ego[:3, :3] = quaternion_wxyz_to_matrix(cs["rotation"])
        sensor2ego[:3, 3] = cs["translation"]
        return Camera(
            name=self.camera,
            width=int(sd["width"]),
            height=int(sd["height"]),
            intrinsics=np.asarray(cs["camera_intrinsic"], dtype=np.float64).reshape(3, 3),
            sensor2ego=sensor2ego,
        )

    def _agent_velocity(self, ann: dict) -> tuple[float | None, float | None]:
        """Global (vx, vy) from the instance's previous annotation; None where there is none."""
        if not ann["prev"]:
            return None, None
        nusc = self.nusc
        prev = nusc.get("sample_annotation", ann["prev"])
        t1 = nusc.get("sample", ann["sample_token"])["timestamp"]
        t0 = nusc.get("sample", prev["sample_token"])["timestamp"]
        if not 0 < t1 - t0 <= AGENT_MAX_GAP_US:
            return None, None
        dt = (t1 - t0) * 1e-6
        return (
            (float(ann["translation"][0]) - float(prev["translation"][0])) / dt,
            (float(ann["translation"][1]) - float(prev["translation"][1])) / dt,
        )

    def _agents(self, sample_token: str) -> list[Agent]:
        nusc, agents = self.nusc, []
        anns = [nusc.get("sample_annotation", t) for t in nusc.get("sample", sample_token)["anns"]]
        if not anns:
            return agents
        yaws = quaternion_wxyz_yaw(
            np.array([ann["rotation"] for ann in anns], dtype=np.float64).reshape(-1, 4)
        )
        for ann, yaw in zip(anns, yaws):
            w, l, h = ann["size"]
            vx, vy = self._agent_velocity(ann)
            x, y, z = ann["translation"]
            agents.append(
                Agent(
                    track_id=ann["instance_token"],
                    category=ann["category_name"],
                    x=float(x),
                    y=float(y),
                    z=float(z),
                    length=float(l),
                    width=float(w),
                    height=float(h),
                    yaw=float(yaw),
                    vx=vx,
                    vy=vy,
                )
            )
        return agents

    def _ego_track(self, scene: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every ego pose of the scene's sample_data, in time order: (P,) us, (P, 2) xy, (P,) yaw."""
        nusc = self.nusc
        by_sample = _sample_data_of_samples(str(self.root.resolve()), self.version)
        poses, token = {}, scene["first_sample_token"]
        while token:
            for sd in by_sample.get(token, []):
                pose = nusc.get("ego_pose", sd["ego_pose_token"])
                poses.setdefault(int(pose["timestamp"]), pose)  # one pose per stamp: the first listed
            token = nusc.get("sample", token)["next"]
        t = np.array(sorted(poses), dtype=np.int64)
        xy = np.array([poses[int(k)]["translation"][:2] for k in t], dtype=np.float64).reshape(-1, 2)
        yaw = np.array([quaternion_wxyz_yaw(poses[int(k)]["rotation"]) for k in t], dtype=np.float64)
        return t, xy, yaw

    def _dynamics(self, scene: dict, t_us: np.ndarray) -> np.ndarray:
        """(N, 5) vx, vy, ax, ay, yaw rate at the keyframe stamps: CAN bus, else causal pose differences."""
        track_t, track_xy, track_yaw = self._ego_track(scene)
        d = causal_ego_dynamics(seconds(track_t), track_xy[:, 0], track_xy[:, 1], track_yaw, POSE_MIN_STEP_S)
        derived = np.stack([d[k] for k in DYNAMICS], axis=1)  # (P, 5)
        out = derived[np.searchsorted(track_t, t_us)]
        can = scene_pose_messages(self.root, scene["name"])
        if can is not None:
            for i, t in enumerate(t_us):
                measured = can.at(int(t))
                if measured is not None:
                    out[i] = measured
        return out

    def _maps(self, location: str, x: np.ndarray, y: np.ndarray) -> list[MapLayer]:
        """drivable_area (and lane) polygons within MAP_BUFFER_M of the ego path, as WKB."""
        from shapely.geometry import LineString, MultiPoint

        polygons = map_polygons(self._resolved, location)
        if polygons is None:
            return []
        pts = np.stack([x, y], axis=1)
        path = LineString(pts) if len(pts) > 1 else MultiPoint(pts)
        return polygons.clipped(path.buffer(MAP_BUFFER_M))

    def read_log(self, log: str) -> LogRecord:
        nusc = self.nusc
        scene = self._scene(log)
        log_rec = nusc.get("log", scene["log_token"])
        keyframes = self._keyframes(scene)
        if not keyframes:
            raise DawnDataError(self.root / self.version / "scene.json", f"scene {log} has no samples")
        poses = [nusc.get("ego_pose", sd["ego_pose_token"]) for sd in keyframes]
        t_us = np.array([p["timestamp"] for p in poses], dtype=np.int64)  # (N,)
        xyz = np.array([p["translation"] for p in poses], dtype=np.float64).reshape(-1, 3)  # (N, 3)
        yaw = np.array([quaternion_wxyz_yaw(p["rotation"]) for p in poses])  # (N,)
        dyn = self._dynamics(scene, t_us)  # (N, 5)
        commands = commands_from_path(t_us, xyz[:, 0], xyz[:, 1], yaw)

        def value(name: str, i: int) -> float | None:
            v = float(dyn[i, DYNAMICS.index(name)])
            return v if math.isfinite(v) else None

        frames = []
        for i, sd in enumerate(keyframes):
            path = Path(nusc.dataroot) / sd["filename"]
            frames.append(
                FrameRecord(
                    timestamp_us=int(t_us[i]),
                    ego_x=float(xyz[i, 0]),
                    ego_y=float(xyz[i, 1]),
                    ego_z=float(xyz[i, 2]),
                    ego_yaw=float(yaw[i]),
                    image=jpeg_loader(path, (int(sd["width"]), int(sd["height"]))),
                    ego_vx=value("vx", i),
                    ego_vy=value("vy", i),
                    ego_ax=value("ax", i),
                    ego_ay=value("ay", i),
                    ego_yaw_rate=value("yaw_rate", i),
                    driving_command=int(commands[i]),
                    agents=self._agents(sd["sample_token"]),
                    source_token=sd["sample_token"],
                    image_path=str(path),
                )
            )
        return LogRecord(
            log_id=scene["name"],
            source=self.name,
            split=official_split(scene["name"]),
            camera=self._camera(keyframes[0]),
            frames=frames,
            map_location=log_rec["location"],
            vehicle=log_rec.get("vehicle"),
            date=log_rec.get("date_captured"),
            description=scene.get("description"),
            source_path=str(self.root),
            maps=self._maps(log_rec["location"], xyz[:, 0], xyz[:, 1]),
        )
