"""NAVSIM / OpenScene logs: `navsim_logs/SPLIT/LOG.pkl` + `sensor_blobs/SPLIT/` + nuPlan maps.

One log = one pickle: a list of 2 Hz frame dicts (OpenScene metadata). Poses are the ego's in the
map frame (translation + wxyz quaternion); boxes are in the ego frame and velocities in the lidar
frame, so agents are rotated into the global frame here. The logs carry no map polygons: those
come from nuPlan's `maps/LOCATION/VERSION/map.gpkg`, read with sqlite3 and cropped around the
log's path.

Ego status. Velocity and acceleration are the recorded `ego_dynamic_state` (ego frame); a log
without it gets the causal derivatives of its poses instead (`kinematics`). The logs record no yaw
rate: it is the causal derivative of the 2 Hz headings (`kinematics.causal_yaw_rate`), the same
function the NAVSIM agent adapter applies to the history headings NAVSIM gives an agent, so both
see one value. The driving command is the recorded one. Nothing is read from a later frame.

Pickles are untrusted: they are loaded with the allow-list unpickler, and every image path they
name must stay inside `sensor_blobs/SPLIT/`.
"""

from __future__ import annotations

import math
import sqlite3
import struct
from datetime import datetime
from functools import lru_cache
from pathlib import Path, PurePosixPath

import numpy as np
import shapely

from dawn_data.commands import UNKNOWN
from dawn_data.errors import DawnDataError
from dawn_data.geometry import quaternion_wxyz_to_matrix, quaternion_wxyz_yaw, wrap_angle
from dawn_data.jpeg import JpegImage, read_jpeg_size
from dawn_data.kinematics import causal_ego_dynamics, seconds
from dawn_data.records import LIGHT_PHASES, Agent, Camera, FrameRecord, LogRecord, MapLayer, TrafficLight
from dawn_data.safe_pickle import load_pickle
from dawn_data.sources.base import Source

CAMERAS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
UNIFIED_CAMERA = {
    "CAM_F0": "CAM_FRONT",
    "CAM_L0": "CAM_FRONT_LEFT",
    "CAM_R0": "CAM_FRONT_RIGHT",
    "CAM_L1": "CAM_LEFT",
    "CAM_R1": "CAM_RIGHT",
    "CAM_L2": "CAM_BACK_LEFT",
    "CAM_R2": "CAM_BACK_RIGHT",
    "CAM_B0": "CAM_BACK",
}
MAP_CROP_M = 100.0
# Unified map layer <- nuPlan GeoPackage layers. The drivable area is what NAVSIM's PDM score
# treats as drivable (roadblocks, roadblock connectors, intersections, car parks) plus nuPlan's
# generic drivable areas; it is written as the union of those polygons.
MAP_LAYERS = {
    "drivable_area": (
        "lane_groups_polygons",
        "lane_group_connectors",
        "intersections",
        "carpark_areas",
        "generic_drivable_areas",
    ),
    "lane": ("lanes_polygons", "gen_lane_connectors_scaled_width_polygons"),
    "crosswalk": ("crosswalks",),
    "walkway": ("walkways",),
    "carpark_area": ("carpark_areas",),
    "intersection": ("intersections",),
}
UNION_LAYERS = frozenset({"drivable_area"})


def split_of_folder(folder: str) -> str:
    """Unified split of a `navsim_logs/` folder: test, val (but not trainval), else train."""
    name = folder.lower()
    if "test" in name:
        return "test"
    if "val" in name and "trainval" not in name:
        return "val"
    return "train"


# ---------------------------------------------------------------------------------------------
# Field access with errors that name the pickle


def _field(frame: dict, key: str, pkl: Path, k: int) -> object:
    if key not in frame:
        raise DawnDataError(pkl, f"frame {k} has no {key!r}")
    return frame[key]


def _timestamp(frame: dict, pkl: Path, k: int) -> int:
    value = _field(frame, "timestamp", pkl, k)
    if isinstance(value, (bool, float)) or not isinstance(value, (int, np.integer)):
        raise DawnDataError(pkl, f"frame {k} timestamp {value!r} is not an integer (microseconds)")
    return int(value)


def _array(value: object, shape: tuple[int, ...], what: str, pkl: Path) -> np.ndarray:
    """`value` as a finite float64 array of `shape` (-1 = any length)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DawnDataError(pkl, f"{what} is not numeric: {exc}") from exc
    if arr.ndim != len(shape) or any(s != -1 and s != a for s, a in zip(shape, arr.shape)):
        raise DawnDataError(pkl, f"{what} has shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise DawnDataError(pkl, f"{what} holds non-finite values")
    return arr


def _lidar2ego(frame: dict, pkl: Path) -> np.ndarray:
    """(4, 4) lidar -> ego: the stored matrix, else translation + quaternion, else identity."""
    if "lidar2ego" in frame:
        return _array(frame["lidar2ego"], (4, 4), "lidar2ego", pkl)
    T = np.eye(4)
    if "lidar2ego_rotation" in frame:
        T[:3, :3] = quaternion_wxyz_to_matrix(
            _array(frame["lidar2ego_rotation"], (4,), "lidar2ego_rotation", pkl)
        )
    if "lidar2ego_translation" in frame:
        T[:3, 3] = _array(frame["lidar2ego_translation"], (3,), "lidar2ego_translation", pkl)
    return T


def safe_blob_path(data_path: object, blobs: Path, pkl: Path) -> Path:
    """`blobs / data_path`, refusing paths that are absolute, climb out of `blobs` or name no file."""
    if not isinstance(data_path, str) or not data_path:
        raise DawnDataError(pkl, f"data_path {data_path!r} is not a relative path string")
    parts = PurePosixPath(data_path.replace("\\", "/"))
    if not parts.parts:  # "." or "./": the folder itself
        raise DawnDataError(pkl, f"data_path {data_path!r} names no file under sensor_blobs/{blobs.name}/")
    if parts.is_absolute() or ".." in parts.parts or "\x00" in data_path or ":" in parts.parts[0]:
        raise DawnDataError(pkl, f"data_path {data_path!r} escapes sensor_blobs/{blobs.name}/")
    return blobs.joinpath(*parts.parts)


# ---------------------------------------------------------------------------------------------
# nuPlan GeoPackage maps


def parse_gpkg_geometry(blob: bytes) -> tuple[tuple[float, float, float, float] | None, bytes]:
    """(envelope (minx, miny, maxx, maxy) or None, WKB) of a GeoPackage geometry blob."""
    if len(blob) < 8 or blob[:2] != b"GP":
        raise ValueError("not a GeoPackage geometry (no 'GP' magic)")
    flags = blob[3]
    if flags & 0b0010_0000:
        raise ValueError("extended GeoPackage geometry types are not supported")
    order = "<" if flags & 1 else ">"
    kind = (flags >> 1) & 0b111
    sizes = {0: 0, 1: 4, 2: 6, 3: 6, 4: 8}
    if kind not in sizes:
        raise ValueError(f"invalid envelope indicator {kind}")
    end = 8 + 8 * sizes[kind]
    if len(blob) < end:
        raise ValueError("geometry blob shorter than its header")
    envelope = None
    if kind:
        minx, maxx, miny, maxy = struct.unpack(order + "4d", blob[8:40])
        envelope = (minx, miny, maxx, maxy)
    return envelope, bytes(blob[end:])


@lru_cache(maxsize=4)
def _gpkg_layers(path: str, mtime_ns: int, size: int) -> dict[str, list[tuple[tuple | None, bytes]]]:
    """Every polygon layer the reader uses: layer -> [(envelope, WKB)]; cached per file version."""
    wanted = {name for names in MAP_LAYERS.values() for name in names}
    out: dict[str, list[tuple[tuple | None, bytes]]] = {}
    try:
        con = sqlite3.connect(f"{Path(path).resolve().as_uri()}?mode=ro", uri=True)
    except sqlite3.Error as exc:
        raise DawnDataError(path, f"cannot open GeoPackage: {exc}") from exc
    try:
        columns = con.execute(
            "SELECT c.table_name, c.column_name, c.srs_id, s.organization, s.definition "
            "FROM gpkg_geometry_columns c LEFT JOIN gpkg_spatial_ref_sys s ON c.srs_id = s.srs_id"
        ).fetchall()
        for table, column, srs_id, _organization, definition in columns:
            if table not in wanted:
                continue
            if srs_id == 4326 or str(definition or "").lstrip().upper().startswith(("GEOGCS", "GEOGCRS")):
                raise DawnDataError(
                    path,
                    f"layer {table} is in geographic coordinates (srs {srs_id}); needs a metric map frame",
                )
            rows = con.execute(
                f'SELECT "{column}" FROM "{table}" WHERE "{column}" IS NOT NULL ORDER BY rowid'
            )
            out[table] = [parse_gpkg_geometry(blob) for (blob,) in rows]
    except sqlite3.Error as exc:
        raise DawnDataError(path, f"not a readable GeoPackage: {exc}") from exc
    except ValueError as exc:
        raise DawnDataError(path, f"bad geometry: {exc}") from exc
    finally:
        con.close()
    return out


@lru_cache(maxsize=4)
def lane_connector_starts(path: str, mtime_ns: int, size: int) -> dict[str, tuple[float, float]]:
    """Lane connector fid -> the first point of its path (where its stop line is); {} without the layer."""
    try:
        con = sqlite3.connect(f"{Path(path).resolve().as_uri()}?mode=ro", uri=True)
    except sqlite3.Error as exc:
        raise DawnDataError(path, f"cannot open GeoPackage: {exc}") from exc
    try:
        found = con.execute(
            "SELECT column_name FROM gpkg_geometry_columns WHERE table_name = 'lane_connectors'"
        ).fetchone()
        if found is None:
            return {}
        out = {}
        for fid, blob in con.execute(f'SELECT fid, "{found[0]}" FROM lane_connectors'):
            if blob is None:
                continue
            coords = shapely.get_coordinates(shapely.from_wkb(parse_gpkg_geometry(blob)[1]))
            if len(coords):
                out[str(fid)] = (float(coords[0, 0]), float(coords[0, 1]))
        return out
    except (sqlite3.Error, ValueError, shapely.errors.GEOSException) as exc:
        raise DawnDataError(path, f"bad lane_connectors layer: {exc}") from exc
    finally:
        con.close()


def _traffic_lights(
    f: dict, k: int, stop_lines: dict[str, tuple[float, float]], pkl: Path
) -> list[TrafficLight] | None:
    """OpenScene `traffic_lights` [(lane connector id, is_red)] with each connector's stop line, and
    each light's phase where the frame has `traffic_light_phases` [(lane connector id, phase)] (the
    synthetic corpus' extension; OpenScene logs lack it)."""
    lights = f.get("traffic_lights")
    if lights is None:
        return None
    phases = {}
    for entry in f.get("traffic_light_phases") or []:
        if not isinstance(entry, (tuple, list)) or len(entry) != 2 or entry[1] not in LIGHT_PHASES:
            raise DawnDataError(
                pkl,
                f"frame {k} traffic_light_phases entry {entry!r} is not (lane_connector_id, phase) "
                f"with phase one of {', '.join(LIGHT_PHASES)}",
            )
        phases[str(entry[0])] = str(entry[1])
    out = []
    for entry in lights:
        if not isinstance(entry, (tuple, list)) or len(entry) != 2:
            raise DawnDataError(
                pkl, f"frame {k} traffic_lights entry {entry!r} is not (lane_connector_id, is_red)"
            )
        key = str(entry[0])
        x, y = stop_lines.get(key, (None, None))
        out.append(TrafficLight(id=key, red=bool(entry[1]), stop_x=x, stop_y=y, phase=phases.get(key)))
    return out


def find_map(maps_root: Path, location: str) -> Path | None:
    """`maps_root/LOCATION/VERSION/map.gpkg` of the highest version present, or None."""
    folder = maps_root / location
    if not folder.is_dir() or location in ("", ".", "..") or "/" in location:
        return None

    def version_key(p: Path) -> tuple:
        return tuple(int(x) if x.isdigit() else -1 for x in p.parent.name.split("."))

    found = sorted(folder.glob("*/map.gpkg"), key=version_key)
    return found[-1] if found else None


def _polygonal(geom: shapely.Geometry) -> list[shapely.Geometry]:
    """The polygons of a geometry (intersections may return collections with lines and points)."""
    if geom.is_empty:
        return []
    if isinstance(geom, shapely.Polygon):
        return [geom] if geom.area > 0 else []
    if isinstance(geom, (shapely.MultiPolygon, shapely.GeometryCollection)):
        return [p for g in geom.geoms for p in _polygonal(g)]
    return []


def map_layers(gpkg: Path, xy: np.ndarray, radius: float = MAP_CROP_M) -> list[MapLayer]:
    """Unified map layers of `gpkg` cropped to `radius` around the path `xy` (F, 2)."""
    stat = gpkg.stat()
    layers = _gpkg_layers(str(gpkg), stat.st_mtime_ns, stat.st_size)
    distinct = np.unique(np.round(xy, 3), axis=0)
    path = shapely.LineString(xy) if len(distinct) > 1 else shapely.Point(xy[0])
    region = path.buffer(radius)
    minx, miny, maxx, maxy = region.bounds
    out = []
    for unified, sources in MAP_LAYERS.items():
        pieces = []
        for table in sources:
            for envelope, wkb in layers.get(table, []):
                if envelope is not None and (
                    envelope[2] < minx or envelope[0] > maxx or envelope[3] < miny or envelope[1] > maxy
                ):
                    continue
                try:
                    geom = shapely.from_wkb(wkb)
                except shapely.errors.ShapelyError as exc:
                    raise DawnDataError(gpkg, f"bad WKB in layer {table}: {exc}") from exc
                if not geom.is_valid:
                    geom = shapely.make_valid(geom)
                pieces.extend(_polygonal(geom.intersection(region)))
        if unified in UNION_LAYERS and pieces:
            pieces = _polygonal(shapely.union_all(pieces))
        if pieces:
            out.append(
                MapLayer(unified, [shapely.to_wkb(p, byte_order=1, output_dimension=2) for p in pieces])
            )
    return out


# ---------------------------------------------------------------------------------------------
# The source


class NavsimSource(Source):
    """NAVSIM / OpenScene: logs are "SPLIT/LOG" (the folder under `navsim_logs/` and the pickle's stem)."""

    name = "navsim"
    OPTIONS = ("split_dirs", "camera", "maps_root")

    def __init__(
        self,
        root: Path,
        split_dirs: list[str] | str | None = None,
        camera: str = "CAM_F0",
        maps_root: Path | None = None,
        **options: object,
    ) -> None:
        super().__init__(root, **options)
        if camera not in CAMERAS:
            raise DawnDataError(root, f"unknown camera {camera!r}; NAVSIM cameras: {', '.join(CAMERAS)}")
        self.camera = camera
        if isinstance(split_dirs, str):  # from the command line: "trainval" or "mini,test"
            split_dirs = [s.strip() for s in split_dirs.split(",") if s.strip()]
        self.split_dirs = list(split_dirs) if split_dirs else None
        self.logs_root = self.root / "navsim_logs"
        self.blobs_root = self.root / "sensor_blobs"
        if maps_root is not None:
            self.maps_root: Path | None = Path(maps_root)
        else:
            self.maps_root = self.root / "maps" if (self.root / "maps").is_dir() else None

    def list_logs(self) -> list[str]:
        if not self.logs_root.is_dir():
            raise DawnDataError(self.logs_root, "no navsim_logs/ folder: not a NAVSIM / OpenScene root")
        if self.split_dirs is None:
            splits = sorted(d.name for d in self.logs_root.iterdir() if d.is_dir())
        else:
            splits = self.split_dirs
            for s in splits:
                if not (self.logs_root / s).is_dir() or s in (".", "..") or "/" in s:
                    raise DawnDataError(self.logs_root / s, "split folder not found")
        return sorted(
            f"{s}/{p.stem}" for s in splits for p in (self.logs_root / s).glob("*.pkl") if p.is_file()
        )

    def _pickle_path(self, log: str) -> tuple[str, str, Path]:
        split, _, name = log.partition("/")
        if not split or not name or "/" in name or split in (".", "..") or name in (".", ".."):
            raise DawnDataError(self.logs_root / log, "NAVSIM log names are SPLIT/LOG")
        return split, name, self.logs_root / split / f"{name}.pkl"

    def read_log(self, log: str) -> LogRecord:
        split, name, pkl = self._pickle_path(log)
        if not pkl.is_file():
            raise DawnDataError(pkl, "log pickle not found")
        frames = load_pickle(pkl)
        if not isinstance(frames, list) or not all(isinstance(f, dict) for f in frames):
            raise DawnDataError(pkl, "expected a list of frame dicts")
        if not frames:
            raise DawnDataError(pkl, "log holds no frames")
        blobs = self.blobs_root / split

        t_us = np.array([_timestamp(f, pkl, k) for k, f in enumerate(frames)], dtype=np.int64)
        order = np.argsort(t_us, kind="stable")
        frames = [frames[i] for i in order]
        t_us = t_us[order]

        trans = np.stack(
            [
                _array(
                    _field(f, "ego2global_translation", pkl, k),
                    (3,),
                    f"frame {k} ego2global_translation",
                    pkl,
                )
                for k, f in enumerate(frames)
            ]
        )  # (F, 3)
        quats = np.stack(
            [
                _array(_field(f, "ego2global_rotation", pkl, k), (4,), f"frame {k} ego2global_rotation", pkl)
                for k, f in enumerate(frames)
            ]
        )  # (F, 4) wxyz
        yaw = quaternion_wxyz_yaw(quats)  # (F,)
        # used where the log records nothing (no ego_dynamic_state), and for the yaw rate
        derived = causal_ego_dynamics(seconds(t_us), trans[:, 0], trans[:, 1], yaw)

        maps: list[MapLayer] = []
        stop_lines: dict[str, tuple[float, float]] = {}
        location = frames[0].get("map_location")
        if self.maps_root is not None and isinstance(location, str):
            gpkg = find_map(self.maps_root, location)
            if gpkg is not None:
                maps = map_layers(gpkg, trans[:, :2])
                if any(f.get("traffic_lights") for f in frames):
                    stat = gpkg.stat()
                    stop_lines = lane_connector_starts(str(gpkg), stat.st_mtime_ns, stat.st_size)

        # every path is checked before any file is opened
        records = [
            self._frame(
                f,
                k,
                t_us[k],
                trans[k],
                quats[k],
                yaw[k],
                {n: v[k] for n, v in derived.items()},
                blobs,
                pkl,
                stop_lines,
            )
            for k, f in enumerate(frames)
        ]
        camera = self._camera(frames[0], blobs, pkl)

        log_name = str(frames[0].get("log_name", name))
        return LogRecord(
            log_id=name,
            source=self.name,
            split=split_of_folder(split),
            camera=camera,
            frames=records,
            map_location=location if isinstance(location, str) else None,
            vehicle=str(frames[0]["vehicle_name"]) if "vehicle_name" in frames[0] else None,
            date=_capture_date(log_name),
            source_path=str(pkl),
            maps=maps,
        )

    def _camera(self, frame: dict, blobs: Path, pkl: Path) -> Camera:
        """The chosen camera of the first frame: size from its image, camera -> ego via the lidar."""
        cam = self._cam_entry(frame, pkl, 0)
        K = _array(_field(cam, "cam_intrinsic", pkl, 0), (3, 3), f"{self.camera} cam_intrinsic", pkl)
        S2L = np.eye(4)
        S2L[:3, :3] = _array(
            _field(cam, "sensor2lidar_rotation", pkl, 0), (3, 3), f"{self.camera} sensor2lidar_rotation", pkl
        )
        S2L[:3, 3] = _array(
            _field(cam, "sensor2lidar_translation", pkl, 0),
            (3,),
            f"{self.camera} sensor2lidar_translation",
            pkl,
        )
        width, height = read_jpeg_size(safe_blob_path(cam.get("data_path"), blobs, pkl))
        return Camera(UNIFIED_CAMERA[self.camera], width, height, K, _lidar2ego(frame, pkl) @ S2L)

    def _cam_entry(self, frame: dict, pkl: Path, k: int) -> dict:
        cams = _field(frame, "cams", pkl, k)
        if not isinstance(cams, dict) or not isinstance(cams.get(self.camera), dict):
            raise DawnDataError(pkl, f"frame {k} has no {self.camera} camera")
        return cams[self.camera]

    def _image_path(self, frame: dict, blobs: Path, pkl: Path, k: int) -> Path:
        """The chosen camera's image; every camera's data_path must stay inside `blobs`."""
        chosen = safe_blob_path(self._cam_entry(frame, pkl, k).get("data_path"), blobs, pkl)
        for cam in frame["cams"].values():
            if isinstance(cam, dict) and "data_path" in cam:
                safe_blob_path(cam["data_path"], blobs, pkl)
        return chosen

    def _frame(
        self,
        f: dict,
        k: int,
        t_us: int,
        trans: np.ndarray,
        quat: np.ndarray,
        yaw: float,
        derived: dict[str, float],
        blobs: Path,
        pkl: Path,
        stop_lines: dict[str, tuple[float, float]],
    ) -> FrameRecord:
        image_path = self._image_path(f, blobs, pkl, k)
        dyn = f.get("ego_dynamic_state")
        if dyn is not None:
            vx, vy, ax, ay = (float(v) for v in _array(dyn, (4,), f"frame {k} ego_dynamic_state", pkl))
        else:
            vx, vy, ax, ay = (derived[n] for n in ("vx", "vy", "ax", "ay"))
        command = None
        if "driving_command" in f:
            one_hot = _array(f["driving_command"], (4,), f"frame {k} driving_command", pkl)
            command = int(np.argmax(one_hot)) if one_hot.any() else UNKNOWN
        return FrameRecord(
            timestamp_us=int(t_us),
            ego_x=float(trans[0]),
            ego_y=float(trans[1]),
            ego_z=float(trans[2]),
            ego_yaw=wrap_angle(float(yaw)),
            image=JpegImage(image_path),
            ego_vx=_finite(vx),
            ego_vy=_finite(vy),
            ego_ax=_finite(ax),
            ego_ay=_finite(ay),
            ego_yaw_rate=_finite(derived["yaw_rate"]),
            driving_command=command,
            agents=self._agents(f, k, trans, quat, yaw, pkl),
            traffic_lights=_traffic_lights(f, k, stop_lines, pkl),
            scenario=str(f["scenario_type"]) if f.get("scenario_type") is not None else None,
            source_token=str(f["token"]) if "token" in f else None,
            image_path=str(image_path),
        )

    def _agents(
        self, f: dict, k: int, trans: np.ndarray, quat: np.ndarray, yaw: float, pkl: Path
    ) -> list[Agent] | None:
        """Boxes of the frame in the global frame; None when the frame carries no annotations."""
        anns = f.get("anns")
        if anns is None:
            return None
        if not isinstance(anns, dict):
            raise DawnDataError(pkl, f"frame {k} anns is not a dict")
        boxes = _array(anns.get("gt_boxes", np.zeros((0, 7))), (-1, 7), f"frame {k} gt_boxes", pkl)
        n = len(boxes)
        names = list(np.asarray(anns.get("gt_names", []), dtype=object).reshape(-1))
        tracks = list(anns.get("track_tokens", []))
        if len(names) != n or len(tracks) != n:
            raise DawnDataError(
                pkl, f"frame {k}: {n} boxes but {len(names)} names and {len(tracks)} track tokens"
            )
        vel = None
        if anns.get("gt_velocity_3d") is not None:
            vel = _array(anns["gt_velocity_3d"], (n, 3), f"frame {k} gt_velocity_3d", pkl)
        R = quaternion_wxyz_to_matrix(quat)
        centres = trans + boxes[:, :3] @ R.T  # (N, 3) global
        if vel is not None:
            vel = vel @ (R @ _lidar2ego(f, pkl)[:3, :3]).T  # lidar frame -> global
        out = []
        for j in range(n):
            out.append(
                Agent(
                    track_id=str(tracks[j]),
                    category=str(names[j]),
                    x=float(centres[j, 0]),
                    y=float(centres[j, 1]),
                    z=float(centres[j, 2]),
                    length=float(boxes[j, 3]),
                    width=float(boxes[j, 4]),
                    height=float(boxes[j, 5]),
                    yaw=wrap_angle(float(boxes[j, 6]) + yaw),
                    vx=None if vel is None else float(vel[j, 0]),
                    vy=None if vel is None else float(vel[j, 1]),
                )
            )
        return out


def _row(columns: dict[str, np.ndarray], k: int) -> dict[str, float]:
    return {name: float(v[k]) for name, v in columns.items()}


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _capture_date(log_name: str) -> str | None:
    """ISO date from an OpenScene log name (YYYY.MM.DD.HH.MM.SS_veh-NN_...), else None."""
    try:
        return datetime.strptime(log_name[:19], "%Y.%m.%d.%H.%M.%S").date().isoformat()
    except ValueError:
        return None
