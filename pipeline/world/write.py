"""Write the embedded world in the real datasets' formats.

Layout under ``out_dir`` (the same as a real R2R data directory, so the real-data
importer reads it unchanged)::

    connectivity/<scan>_connectivity.json   Matterport3D navigation graphs (+ scans.txt)
    R2R/R2R_<split>.json                    train, val_seen, val_unseen, test
    FGR2R/FGR2R_<split>.json                the same paths + new_instructions + chunk_view
    houses/<scan>.json                      the scene (house_to_dict), for rendering
    ground_truth/objects.parquet            (scan, object_id, class_name, room_id, cx..ez, supported_by)
    ground_truth/rooms.parquet              (scan, room_id, type, x0, y0, x1, y1)
    ground_truth/viewpoint_rooms.parquet    (scan, viewpoint, room_id, room)
    world.json                              config + counts; written last (the completion marker)

Every file is written to a temporary name in its directory and renamed into place, and
the bytes depend only on the config: keys sorted, floats rounded, no timestamps.
"""
from __future__ import annotations

import io
import json
import math
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from pipeline.atomic import atomic_bytes
from pipeline.perception import camera
from pipeline.world.generate import (SPLITS, Obstacles, WorldConfig, generate_house, house_rng, random_scan_id,
                       sample_paths, segments_blocked)
from pipeline.world.house import House, house_from_dict, house_to_dict
from pipeline.world.instructions import InstructionWriter

WORLD_FORMAT = 1


class WorldFileError(ValueError):
    """A world file that is missing a field or is not what `write_world` writes."""


def _json_bytes(obj, indent=None) -> bytes:
    seps = (",", ":") if indent is None else (",", ": ")
    return (json.dumps(obj, sort_keys=True, indent=indent, separators=seps, allow_nan=False) + "\n").encode()


def _parquet_bytes(table: pa.Table) -> bytes:
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd")
    return buf.getvalue()


def skybox_rotation(yaw, tilt_axis, tilt) -> np.ndarray:
    """(..., 3, 3) pose rotations the way Matterport3D's are built: a camera frame (x right,
    y down, z forward = the centre of skybox face 3) looking level at heading ``yaw`` (clockwise
    from +y), then leaned by ``tilt`` radians about the horizontal axis at angle ``tilt_axis``
    from +x. Columns = the skybox frame's axes in world coordinates."""
    level = camera.camera_rotation(yaw, np.zeros_like(np.asarray(yaw, dtype=float)))
    a, t = np.broadcast_arrays(np.asarray(tilt_axis, dtype=float), np.asarray(tilt, dtype=float))
    k = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=-1)  # unit horizontal axis
    kx = np.zeros(a.shape + (3, 3))
    kx[..., 0, 1], kx[..., 0, 2], kx[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    kx = kx - np.swapaxes(kx, -1, -2)
    s, c = np.sin(t)[..., None, None], np.cos(t)[..., None, None]
    lean = np.eye(3) + s * kx + (1 - c) * (kx @ kx)  # Rodrigues
    return lean @ level


def connectivity_records(house: House, rng: np.random.Generator) -> list[dict]:
    """Matterport3D connectivity entries: pose (4x4 row-major, camera position in the last
    column, rotation = :func:`skybox_rotation`, the frame the skyboxes are rendered in),
    included, visible, unobstructed (symmetric, = the house's edges), height.

    visible = unobstructed plus every viewpoint seen over the furniture (walls and objects
    taller than the camera block the view).
    """
    n = len(house.viewpoints)
    xy = np.array([(v.x, v.y) for v in house.viewpoints])
    unob = np.zeros((n, n), bool)
    for a, b in house.edges:
        unob[a, b] = unob[b, a] = True
    obs = Obstacles.of(house)
    i, j = np.triu_indices(n, 1)
    seen = ~segments_blocked(xy[i], xy[j], np.concatenate([obs.walls, obs.occluders]))
    vis = unob.copy()
    vis[i[seen], j[seen]] = True
    vis[j[seen], i[seen]] = True
    yaw = rng.uniform(0, 2 * math.pi, n)  # heading of skybox face 3, as real panoramas have one
    # real poses lean by up to ~1.5 deg; a tilt about a random horizontal axis makes the skybox
    # path exercise a full 3-D rotation, not just a turn about z
    tilt_axis = rng.uniform(0, 2 * math.pi, n)
    tilt = np.deg2rad(rng.uniform(0.0, 2.0, n))
    rot = skybox_rotation(yaw, tilt_axis, tilt)
    out = []
    for k, v in enumerate(house.viewpoints):
        pose = np.eye(4)
        pose[:3, :3] = rot[k]
        pose[:3, 3] = (v.x, v.y, v.z)
        out.append({"image_id": v.viewpoint, "pose": [round(float(p), 6) + 0.0 for p in pose.reshape(-1)],
                    "included": True, "visible": vis[k].tolist(), "unobstructed": unob[k].tolist(),
                    "height": round(float(v.z), 6)})
    return out


def _round_house(d: dict) -> dict:
    """Floats of a house dict rounded to mm (they already are; this keeps the text stable)."""
    if isinstance(d, dict):
        return {k: _round_house(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_round_house(v) for v in d]
    if isinstance(d, float):
        return round(d, 4) + 0.0
    return d


def _tables(houses: list[House]) -> dict[str, pa.Table]:
    o_rows, r_rows, v_rows = [], [], []
    for h in houses:
        room_type = {r.room_id: r.type for r in h.rooms}
        for o in h.objects:
            o_rows.append((h.scan, o.object_id, o.class_name, o.room_id, *o.box.center, *o.box.extent,
                           o.supported_by))
        for r in h.rooms:
            r_rows.append((h.scan, r.room_id, r.type, r.x0, r.y0, r.x1, r.y1))
        for v in h.viewpoints:
            v_rows.append((h.scan, v.viewpoint, v.room_id, room_type[v.room_id]))

    def table(rows, schema):
        cols = list(zip(*rows)) if rows else [[] for _ in schema]
        return pa.table([pa.array(list(c), type=f.type) for c, f in zip(cols, schema)], schema=schema)

    f64, i32, s = pa.float64(), pa.int32(), pa.string()
    return {
        "objects": table(o_rows, pa.schema([("scan", s), ("object_id", i32), ("class_name", s), ("room_id", i32),
                                            ("cx", f64), ("cy", f64), ("cz", f64), ("ex", f64), ("ey", f64),
                                            ("ez", f64), ("supported_by", i32)])),
        "rooms": table(r_rows, pa.schema([("scan", s), ("room_id", i32), ("type", s), ("x0", f64), ("y0", f64),
                                          ("x1", f64), ("y1", f64)])),
        "viewpoint_rooms": table(v_rows, pa.schema([("scan", s), ("viewpoint", s), ("room_id", i32), ("room", s)])),
    }


def _house_start(config: WorldConfig, group: str, index: int, seen: set[str]):
    """The house's rng and its scan id: the id is the rng's first draw, so ids are a pure
    function of the config (``scan_ids``) and the DAG can shard by scan before building."""
    rng = house_rng(config, group, index, 0)
    scan = random_scan_id(rng)
    while scan in seen:  # 62**11 ids: never in practice, but ids must be unique
        scan = random_scan_id(rng)
    seen.add(scan)
    return rng, scan


def scan_ids(config: WorldConfig) -> list[str]:
    """Scan ids of the world ``config`` generates, in plan order, without generating it."""
    seen: set[str] = set()
    return [_house_start(config, g, i, seen)[1] for g, i in config.house_plan()]


def build_world(config: WorldConfig, progress: Callable[[int, int], None] | None = None):
    """Generate every house and its paths and instructions (nothing is written).

    Returns (houses, records): records[split] is a list of FGR2R-style dicts.
    """
    plan = config.house_plan()
    houses, records = [], {s: [] for s in SPLITS}
    scans_seen, path_id = set(), 1
    for n, (group, index) in enumerate(tqdm(plan, desc="world houses", unit="house", disable=None)):
        rng, scan = _house_start(config, group, index, scans_seen)
        house = generate_house(rng, scan, config)
        houses.append(house)
        prng = house_rng(config, group, index, 1)
        paths = sample_paths(prng, house, config.paths_per_house(group), config)
        writer = InstructionWriter(house)
        for split, specs in paths.items():
            for spec in specs:
                ins = writer.describe(prng, spec.path, spec.heading, config.instructions_per_path)
                records[split].append({
                    "distance": round(spec.distance, 2),
                    "scan": scan,
                    "path_id": path_id,
                    "path": [house.viewpoints[k].viewpoint for k in spec.path],
                    "heading": spec.heading,
                    "instructions": [x.text for x in ins],
                    "new_instructions": repr([x.sub_instructions for x in ins]),
                    "chunk_view": [x.chunk_view for x in ins],
                })
                path_id += 1
        if progress is not None:
            progress(n + 1, len(plan))
    return houses, records


def write_world(config: WorldConfig, out_dir: Path, progress: Callable[[int, int], None] | None = None,
                parquet_metadata: dict[str, str] | None = None) -> dict:
    """Generate the world of `config` and write it under `out_dir`; returns a summary dict.

    progress(done, total) is called once per generated house. `parquet_metadata` is added
    to the schema metadata of every Parquet file (the world config is always there, under
    "world_config"). Files of scans that are no longer part of the world are removed.
    """
    out_dir = Path(out_dir)
    houses, records = build_world(config, progress)
    files: list[Path] = []

    def put(rel: str, data: bytes):
        atomic_bytes(out_dir / rel, data)
        files.append(Path(rel))

    for h in houses:
        crng = np.random.default_rng([config.seed, 7, *h.scan.encode()])
        put(f"connectivity/{h.scan}_connectivity.json", _json_bytes(connectivity_records(h, crng)))
        put(f"houses/{h.scan}.json", _json_bytes(_round_house(house_to_dict(h))))
    put("connectivity/scans.txt", "".join(f"{h.scan}\n" for h in sorted(houses, key=lambda h: h.scan)).encode())
    r2r_keys = ("distance", "scan", "path_id", "path", "heading", "instructions")
    for split in SPLITS:
        recs = records[split]
        put(f"R2R/R2R_{split}.json", _json_bytes([{k: r[k] for k in r2r_keys} for r in recs], indent=4))
        put(f"FGR2R/FGR2R_{split}.json", _json_bytes(recs, indent=4))
    meta = {"world_config": json.dumps(config.to_dict(), sort_keys=True)}
    meta.update(parquet_metadata or {})
    for name, table in _tables(houses).items():
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), **meta})
        put(f"ground_truth/{name}.parquet", _parquet_bytes(table))

    # stale scans of an earlier, bigger world would otherwise be picked up by a glob
    keep = {out_dir / f for f in files}
    for pattern in ("connectivity/*_connectivity.json", "houses/*.json"):
        for f in out_dir.glob(pattern):
            if f not in keep:
                f.unlink()

    groups = {g: [h.scan for h, (gg, _) in zip(houses, config.house_plan()) if gg == g]
              for g in ("seen", "val_unseen", "test")}
    summary = {
        "format": WORLD_FORMAT,
        "config": config.to_dict(),
        "scans": {"train": groups["seen"], "val_seen": groups["seen"], "val_unseen": groups["val_unseen"],
                  "test": groups["test"]},
        "houses": len(houses),
        "viewpoints": sum(len(h.viewpoints) for h in houses),
        "edges": sum(len(h.edges) for h in houses),
        "objects": sum(len(h.objects) for h in houses),
        "paths": {s: len(records[s]) for s in SPLITS},
        "instructions": {s: sum(len(r["instructions"]) for r in records[s]) for s in SPLITS},
        "files": sorted(str(f) for f in files) + ["world.json"],
    }
    atomic_bytes(out_dir / "world.json", _json_bytes(summary, indent=2))
    return summary


def _jpeg_bytes(rgb: np.ndarray, quality: int) -> bytes:
    from PIL import Image  # noqa: PLC0415

    buf = io.BytesIO()
    Image.fromarray(rgb, "RGB").save(buf, "JPEG", quality=int(quality))
    return buf.getvalue()


def _png16_bytes(a: np.ndarray) -> bytes:
    from PIL import Image  # noqa: PLC0415

    buf = io.BytesIO()
    # mode I;16: 16-bit grey; zlib level 1 like OpenCV's default, which MatterSim's script uses
    Image.fromarray(np.ascontiguousarray(a, dtype=np.uint16)).save(buf, "PNG", compress_level=1)
    return buf.getvalue()


def write_skyboxes(house: House, poses: dict[str, np.ndarray], skybox_dir: Path, face_size: int = 256,
                   depth_size: int | None = None, quality: int = 95, supersample: int = 1, small: bool = False,
                   progress: Callable[[int, int], None] | None = None) -> list[Path]:
    """Write every viewpoint's skybox in Matterport3D's layout and encodings:
    ``<skybox_dir>/<scan>/matterport_skybox_images/<pano>_skybox<k>_sami.jpg`` (k = 0..5, JPEG
    faces of ``face_size``) and ``<pano>_skybox_depth_small.png`` (uint16 range in 0.25 mm,
    six ``depth_size`` faces side by side, MatterSim's name); ``small`` also writes MatterSim's
    ``<pano>_skybox_small.jpg`` strip. ``poses``: image_id -> 4x4 pose (the connectivity file's),
    whose rotation is the frame the faces are rendered in. Each file is written atomically.
    Returns the files written, relative to ``skybox_dir``."""
    from pipeline.perception import skybox as sb  # noqa: PLC0415
    from pipeline.world.render import HouseRenderer  # noqa: PLC0415 - open3d only when skyboxes are made

    renderer = HouseRenderer(house)
    out: list[Path] = []
    root = Path(skybox_dir)
    for i, v in enumerate(house.viewpoints):
        if v.viewpoint not in poses:
            raise WorldFileError(f"house {house.scan}: viewpoint {v.viewpoint}: expected a pose, got none")
        sky = renderer.render_skybox(v, np.asarray(poses[v.viewpoint])[:3, :3], face_size, depth_size, supersample)
        files = {sb.FACE_FILE.format(pano=v.viewpoint, k=k): _jpeg_bytes(sky["faces"][k], quality)
                 for k in range(sb.N_FACES)}
        if small:
            files[sb.SMALL_FILE.format(pano=v.viewpoint)] = _jpeg_bytes(np.concatenate(list(sky["faces"]), 1), quality)
        files[sb.DEPTH_FILE.format(pano=v.viewpoint)] = _png16_bytes(sky["depth"])
        for name, data in files.items():
            rel = Path(house.scan) / sb.SKYBOX_SUBDIR / name
            atomic_bytes(root / rel, data)
            out.append(rel)
        if progress is not None:
            progress(i + 1, len(house.viewpoints))
    return out


def load_house(world_dir: Path, scan: str) -> House:
    """The scene of one scan from `<world_dir>/houses/<scan>.json`."""
    path = Path(world_dir) / "houses" / f"{scan}.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no house file for scan {scan!r} (was the world written to {world_dir}?)")
    try:
        d = json.loads(path.read_bytes())
    except json.JSONDecodeError as e:
        raise WorldFileError(f"{path}: line {e.lineno} column {e.colno}: expected valid JSON: {e.msg}") from None
    if not isinstance(d, dict):
        raise WorldFileError(f"{path}: expected a JSON object (house_to_dict), got {type(d).__name__}")
    for key in ("scan", "rooms", "doors", "walls", "objects", "viewpoints", "edges"):
        if key not in d:
            raise WorldFileError(f"{path}: field '{key}': expected a house field, got missing")
    if d["scan"] != scan:
        raise WorldFileError(f"{path}: field 'scan': expected {scan!r}, got {d['scan']!r}")
    try:
        return house_from_dict(d)
    except (KeyError, TypeError, ValueError) as e:
        raise WorldFileError(f"{path}: expected house_to_dict's layout: {e}") from None


def load_world_summary(world_dir: Path) -> dict:
    """`world.json` of a written world (it exists only once writing has finished)."""
    path = Path(world_dir) / "world.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no world summary (the world was not written, or writing did not finish)")
    return json.loads(path.read_bytes())
