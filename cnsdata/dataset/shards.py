"""MCAP shards: the on-disk format of every dataset (docs/data-format.md is the contract).

One shard is one deterministic unit of work holding many samples. Per sample, all messages
share ``log_time`` (simulation time derived from the sample index, never the wall clock):

==========================  ===========================  ==================================
topic                       schema                       content
==========================  ===========================  ==================================
/sample                     cnsv2.Sample (JSON)          ids, split, d*, label, poses, K
/desired/calibration        foxglove.CameraCalibration   K, P of the desired image
/desired/image              foxglove.CompressedImage     png or jpeg, frame desired_camera
/current/calibration        foxglove.CameraCalibration   K, P of the current image
/current/image              foxglove.CompressedImage     png or jpeg, frame current_camera
/desired/depth (optional)   foxglove.RawImage            32FC1 metres or 16UC1 mm, maybe strided
/current/depth (optional)   foxglove.RawImage            32FC1 metres or 16UC1 mm, maybe strided
/tf                         foxglove.FrameTransform      world -> desired_camera,
                                                         world -> current_camera,
                                                         world -> object_<k>
==========================  ===========================  ==================================

Scene specs travel as attachments ``scenes/<scene_id>.json``; provenance is the metadata
record ``cnsv2.provenance``. A shard is written to ``NAME.partial``, flushed, fsynced and
renamed, so a file named ``*.mcap`` is always complete; into an object store, it is written to
an unnamed local temporary file and uploaded whole when complete (:meth:`ShardWriter.to_root`).
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set
from scipy.spatial.transform import Rotation

from .. import __version__
from ..errors import ShardError
from ..fileio import file_sha256, fsync_dir, name_failed_write, stream_sha256
from ..geometry import Intrinsics, quat_from_matrix
from ..png import encode_png, sub_png_rows, unfilter_sub

LIBRARY = f"cnsv2-pipeline/{__version__}"
"""Fixed writer identity: the same recipe and seed give byte-identical shards."""
PROFILE = "cnsv2"
SAMPLE_SCHEMA = "cnsv2.Sample"
SAMPLE_PERIOD_NS = 1_000_000_000
"""Offline samples are one simulated second apart: sample g is logged at g seconds."""
CHUNK_SIZE = 4 * 1024 * 1024
WORLD_FRAME = "world"
CAMERA_FRAMES = {"desired": "desired_camera", "current": "current_camera"}
SAMPLE_JSON_SCHEMA = {
    "title": SAMPLE_SCHEMA,
    "type": "object",
    "properties": {
        "index": {"type": "integer", "description": "sample index in the dataset"},
        "sample_id": {"type": "string"},
        "scene_id": {"type": "string"},
        "scene_ref": {"type": "string", "description": "attachment holding the scene spec"},
        "split": {"type": "string", "enum": ["train", "val", "test"]},
        "d_star": {"type": "number", "description": "scene scale (m): depth of the scene centre in the desired camera"},
        "label": {"type": "array", "items": {"type": "number"}, "description": "normalised PBVS velocity [nu; omega]"},
        "T_world_des": {"type": "array", "items": {"type": "number"}, "description": "4x4 row-major"},
        "T_world_cur": {"type": "array", "items": {"type": "number"}, "description": "4x4 row-major"},
        "K": {"type": "object"},
        "codec": {"type": "string"},
        "episode": {"type": "object", "description": "DAgger fields (episode, step, beta, expert_acted, checkpoint_step)"},
    },
}
TOPICS = (
    "/sample",
    "/desired/calibration",
    "/desired/image",
    "/current/calibration",
    "/current/image",
    "/desired/depth",
    "/current/depth",
    "/tf",
)
REQUIRED_TOPICS = ("/sample", "/desired/calibration", "/desired/image", "/current/calibration", "/current/image", "/tf")
SCHEMAS = {
    "/sample": SAMPLE_SCHEMA,
    "/desired/calibration": "foxglove.CameraCalibration",
    "/current/calibration": "foxglove.CameraCalibration",
    "/desired/image": "foxglove.CompressedImage",
    "/current/image": "foxglove.CompressedImage",
    "/desired/depth": "foxglove.RawImage",
    "/current/depth": "foxglove.RawImage",
    "/tf": "foxglove.FrameTransform",
}


@dataclass
class Sample:
    """One current/desired pair as stored in a shard.

    Poses are ``T_world_cam`` in OpenCV camera frames (metres); ``label`` is the normalised
    PBVS velocity (unit world, canonical camera, gain 1). Images are encoded bytes (``codec``
    png or jpeg) unless decoded by the reader.
    """

    index: int
    sample_id: str
    scene_id: str
    split: str
    d_star: float
    label: np.ndarray
    T_world_des: np.ndarray
    T_world_cur: np.ndarray
    K: Intrinsics
    codec: str
    desired_image: bytes | np.ndarray
    current_image: bytes | np.ndarray
    desired_depth: np.ndarray | None = None
    current_depth: np.ndarray | None = None
    objects: dict[str, np.ndarray] = field(default_factory=dict)
    episode: dict | None = None
    scene_ref: str = ""
    depth_encoding: str = "32FC1"
    """How the writer stores the depth maps (float32 metres here, whatever the encoding)."""

    def record(self) -> dict:
        rec = {
            "index": int(self.index),
            "sample_id": self.sample_id,
            "scene_id": self.scene_id,
            "scene_ref": self.scene_ref or scene_attachment_name(self.scene_id),
            "split": self.split,
            "d_star": float(self.d_star),
            "label": [float(x) for x in self.label],
            "T_world_des": [float(x) for x in np.asarray(self.T_world_des).ravel()],
            "T_world_cur": [float(x) for x in np.asarray(self.T_world_cur).ravel()],
            "K": self.K.to_dict(),
            "codec": self.codec,
        }
        if self.episode is not None:
            rec["episode"] = self.episode
        return rec


def scene_attachment_name(scene_id: str) -> str:
    return f"scenes/{scene_id}.json"


def log_time_of(index: int) -> int:
    return int(index) * SAMPLE_PERIOD_NS


def _stamp(msg, t_ns: int):
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(t_ns), 1_000_000_000)


def _calibration(K: Intrinsics, frame: str, t_ns: int) -> CameraCalibration:
    m = CameraCalibration(frame_id=frame, width=K.width, height=K.height, distortion_model="")
    _stamp(m, t_ns)
    m.K.extend(K.K.ravel().tolist())
    m.R.extend(np.eye(3).ravel().tolist())
    m.P.extend(np.concatenate([K.K, np.zeros((3, 1))], axis=1).ravel().tolist())
    return m


def _transform(T: np.ndarray, parent: str, child: str, t_ns: int) -> FrameTransform:
    m = FrameTransform(parent_frame_id=parent, child_frame_id=child)
    _stamp(m, t_ns)
    m.translation.x, m.translation.y, m.translation.z = (float(v) for v in T[:3, 3])
    m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w = quat_from_matrix(T[:3, :3])
    return m


def transform_to_matrix(m: FrameTransform) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w]).as_matrix()
    T[:3, 3] = [m.translation.x, m.translation.y, m.translation.z]
    return T


DEPTH_ENCODINGS = ("32FC1", "16UC1")
"""32FC1: float32 metres; 16UC1: uint16 millimetres (0 = no surface, as in the renders)."""


def depth_stride_view(depth: np.ndarray, stride: int) -> np.ndarray:
    """Every ``stride``-th pixel of a depth map along both axes, at the centre of each
    stride x stride cell (pixel ``stride * i + stride // 2``)."""
    return depth if stride == 1 else depth[stride // 2 :: stride, stride // 2 :: stride]


def _depth_message(depth: np.ndarray, frame: str, t_ns: int, encoding: str = "32FC1") -> RawImage:
    if encoding == "16UC1":
        mm = np.rint(np.asarray(depth, dtype=np.float64) * 1000.0)
        d = np.ascontiguousarray(np.clip(mm, 0, 65535), dtype="<u2")
    elif encoding == "32FC1":
        d = np.ascontiguousarray(depth, dtype="<f4")
    else:
        raise ValueError(f"unknown depth encoding {encoding!r} (one of {DEPTH_ENCODINGS})")
    m = RawImage(frame_id=frame, width=d.shape[1], height=d.shape[0], encoding=encoding,
                 step=d.itemsize * d.shape[1], data=d.tobytes())
    _stamp(m, t_ns)
    return m


def decode_depth(payload: bytes) -> np.ndarray:
    """A ``foxglove.RawImage`` depth payload -> float32 metres [h, w] (0 where no surface)."""
    r = RawImage.FromString(payload)
    if r.encoding == "16UC1":
        d = np.frombuffer(r.data, "<u2").astype(np.float32) * np.float32(0.001)
    elif r.encoding in ("32FC1", ""):
        d = np.frombuffer(r.data, "<f4")
    else:
        raise ValueError(f"depth encoding {r.encoding!r} is not one of {DEPTH_ENCODINGS}")
    if d.size != r.width * r.height:
        raise ValueError(f"depth holds {d.size} values for {r.width} x {r.height}")
    return d.reshape(r.height, r.width)


class ShardWriter:
    """Write one shard atomically: ``NAME.partial`` until :meth:`close` renames it.

    Use as a context manager; if the block raises, the partial file is removed and nothing
    named ``NAME`` appears. :meth:`to_root` writes into a dataset root, local or in a store.
    """

    def __init__(self, path: str | Path, provenance: dict[str, str], chunk_size: int = CHUNK_SIZE, _store=None):
        self._store = _store  # (StoreRoot, rel): upload on close instead of renaming
        if _store is None:
            self.path = Path(path)
            self.partial = self.path.with_name(self.path.name + ".partial")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.partial, "wb")
        else:
            self.path = self.partial = None
            # Unnamed (unlinked on creation): a killed writer leaves nothing behind, and the
            # store sees the shard only once it is complete.
            self._file = tempfile.TemporaryFile(prefix="cnsv2-shard-")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_data_crcs=True)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._channels: dict[str, int] = {}
        self._scenes: dict[str, str] = {}
        self._provenance = {k: str(v) for k, v in sorted(provenance.items())}
        self.count = 0
        self.sha256: str | None = None

    def _channel(self, topic: str, proto_cls=None) -> int:
        if topic not in self._channels:
            if proto_cls is None:
                sid = self._writer.register_schema(
                    SAMPLE_SCHEMA, "jsonschema", json.dumps(SAMPLE_JSON_SCHEMA, sort_keys=True).encode()
                )
                self._channels[topic] = self._writer.register_channel(topic, "json", sid)
            else:
                fds = build_file_descriptor_set(proto_cls)
                sid = self._writer.register_schema(proto_cls.DESCRIPTOR.full_name, "protobuf", fds.SerializeToString(deterministic=True))
                self._channels[topic] = self._writer.register_channel(topic, "protobuf", sid)
        return self._channels[topic]

    def _write(self, topic: str, msg, t_ns: int, seq: int):
        if isinstance(msg, dict):
            data = json.dumps(msg, sort_keys=True, separators=(",", ":")).encode()
            cid = self._channel(topic)
        else:
            data = msg.SerializeToString(deterministic=True)
            cid = self._channel(topic, type(msg))
        self._writer.add_message(cid, log_time=t_ns, data=data, publish_time=t_ns, sequence=seq)

    def add_scene(self, scene_id: str, spec: dict) -> None:
        """Attach a scene spec once per shard (written at the end, indexed in the summary)."""
        self._scenes.setdefault(scene_id, json.dumps(spec, sort_keys=True, separators=(",", ":")))

    def add(self, s: Sample) -> None:
        t = log_time_of(s.index)
        seq = s.index
        self._write("/sample", s.record(), t, seq)
        for role, img, depth, T in (
            ("desired", s.desired_image, s.desired_depth, s.T_world_des),
            ("current", s.current_image, s.current_depth, s.T_world_cur),
        ):
            frame = CAMERA_FRAMES[role]
            self._write(f"/{role}/calibration", _calibration(s.K, frame, t), t, seq)
            img_msg = CompressedImage(frame_id=frame, data=bytes(img), format=s.codec)
            _stamp(img_msg, t)
            self._write(f"/{role}/image", img_msg, t, seq)
            if depth is not None:
                self._write(f"/{role}/depth", _depth_message(depth, frame, t, s.depth_encoding), t, seq)
            self._write("/tf", _transform(T, WORLD_FRAME, frame, t), t, seq)
        for name, T in sorted(s.objects.items()):
            self._write("/tf", _transform(T, WORLD_FRAME, name, t), t, seq)
        self.count += 1
        # One chunk per sample: a reader that wants some samples only (a loader worker) skips
        # the chunks of the others without decompressing them.
        self._writer.flush()

    @classmethod
    def to_root(cls, root, rel: str, provenance: dict[str, str], chunk_size: int = CHUNK_SIZE) -> "ShardWriter":
        """A writer of the shard ``rel`` (e.g. ``shards/shard-00000.mcap``) of a dataset root
        (:func:`cnsdata.storage.open_root`): ``NAME.partial`` and a rename in a local folder;
        in a store, an unnamed temporary file uploaded whole by :meth:`close`. The bytes are
        the same either way."""
        from ..storage import open_root

        root = open_root(root)
        if root.is_local:
            return cls(root.path / rel, provenance, chunk_size)
        return cls(None, provenance, chunk_size, _store=(root, rel))

    def close(self) -> str:
        """Finish, fsync, rename into place (or upload); returns the shard's sha256."""
        for scene_id, text in sorted(self._scenes.items()):
            self._writer.add_attachment(0, 0, scene_attachment_name(scene_id), "application/json", text.encode())
        self._writer.add_metadata("cnsv2.provenance", self._provenance)
        self._writer.finish()
        self._file.flush()
        if self._store is not None:
            root, rel = self._store
            try:
                self.sha256 = stream_sha256(self._file)
                root.put_file(rel, self._file)
            finally:
                self._file.close()
            return self.sha256
        os.fsync(self._file.fileno())
        self._file.close()
        self.sha256 = file_sha256(self.partial)
        os.replace(self.partial, self.path)
        fsync_dir(self.path.parent)
        return self.sha256

    def abort(self) -> None:
        """Drop the shard: close the file and remove the partial one."""
        try:
            self._file.close()
        except OSError:
            pass  # on a full disk the close's flush fails too; the partial file goes either way
        finally:
            if self.partial is not None:
                self.partial.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            try:
                self.close()
            except BaseException as failed:  # nothing named NAME, nothing partial left
                self.abort()
                name_failed_write(failed, self._name)
                raise
        else:
            self.abort()
            name_failed_write(exc, self._name)  # the mcap writer's flush names no file
        return False

    @property
    def _name(self) -> str:
        """The shard this writer is for: its path, or its name in the store."""
        return str(self.path) if self.path is not None else self._store[1]


# ----------------------------------------------------------------------------------- reading


def decode_image(data: bytes) -> np.ndarray:
    """Encoded png/jpeg bytes -> uint8 RGB [H, W, 3]."""
    import cv2

    rows = sub_png_rows(data)
    if rows is not None:
        rgb = np.empty(rows.shape, np.uint8)
        unfilter_sub(rows, rgb)
        return rgb
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("image does not decode")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def encode_image(rgb: np.ndarray, codec: str, jpeg_quality: int = 95) -> bytes:
    """uint8 RGB [H, W, 3] -> png or jpeg bytes."""
    if codec == "png":
        return encode_png(rgb)
    if codec != "jpeg":
        raise ValueError(f"unknown codec {codec!r} (png or jpeg)")
    import cv2

    bgr = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:
        raise RuntimeError("image encoding failed")
    return buf.tobytes()


def _open_reader(path: Path, f, validate_crcs: bool):
    try:
        return make_reader(f, validate_crcs=validate_crcs)
    except (McapError, ValueError, EOFError, OSError) as exc:
        raise ShardError(f"not a readable MCAP file ({exc})", path) from None


def _parse_sample_group(path: Path, rec: dict, msgs: dict, decode: bool, objects: dict) -> Sample:
    def img(role):
        m = msgs.get(f"/{role}/image")
        if m is None:
            raise ShardError(f"sample {rec.get('index')}: no /{role}/image message", path)
        data = CompressedImage.FromString(m).data
        return decode_image(data) if decode else data

    def depth(role):
        m = msgs.get(f"/{role}/depth")
        if m is None:
            return None
        try:
            return decode_depth(m)
        except ValueError as exc:
            raise ShardError(f"sample {rec.get('index')}: /{role}/depth: {exc}", path) from None

    return Sample(
        index=rec["index"],
        sample_id=rec["sample_id"],
        scene_id=rec["scene_id"],
        split=rec["split"],
        d_star=rec["d_star"],
        label=np.array(rec["label"], dtype=np.float64),
        T_world_des=np.array(rec["T_world_des"], dtype=np.float64).reshape(4, 4),
        T_world_cur=np.array(rec["T_world_cur"], dtype=np.float64).reshape(4, 4),
        K=Intrinsics.from_dict(rec["K"]),
        codec=rec["codec"],
        desired_image=img("desired"),
        current_image=img("current"),
        desired_depth=depth("desired"),
        current_depth=depth("current"),
        objects=objects,
        episode=rec.get("episode"),
        scene_ref=rec.get("scene_ref", ""),
    )


def iter_raw_groups(path: str | Path, validate_crcs: bool = False) -> Iterator[tuple[dict, dict, dict]]:
    """Yield (sample record, {topic: payload bytes}, {frame: tf payload}) per sample, in file
    order. Payloads are left undecoded so callers decode only what they need."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            reader = _open_reader(path, f, validate_crcs)
            rec, msgs, tfs, current_t = None, {}, {}, None
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                if message.log_time != current_t and rec is not None:
                    yield rec, msgs, tfs
                    rec, msgs, tfs = None, {}, {}
                current_t = message.log_time
                if channel.topic == "/sample":
                    rec = json.loads(message.data)
                elif channel.topic == "/tf":
                    tfs[len(tfs)] = message.data
                else:
                    msgs[channel.topic] = message.data
            if rec is not None:
                yield rec, msgs, tfs
    except ShardError:
        raise
    except FileNotFoundError:
        raise ShardError("shard file is missing", path) from None
    except (McapError, ValueError, EOFError, OSError, KeyError, json.JSONDecodeError) as exc:
        raise ShardError(f"corrupt shard ({type(exc).__name__}: {exc})", path) from None
    except Exception as exc:  # zstd and struct errors surface with their own types
        raise ShardError(f"corrupt shard ({type(exc).__name__}: {exc})", path) from None


def read_shard(path: str | Path, decode_images: bool = True, validate_crcs: bool = False) -> Iterator[Sample]:
    """Every sample of a shard, in order. Corruption raises :class:`ShardError` naming it."""
    path = Path(path)
    for rec, msgs, tfs in iter_raw_groups(path, validate_crcs):
        objects = {}
        for data in tfs.values():
            m = FrameTransform.FromString(data)
            if m.child_frame_id.startswith("object_"):
                objects[m.child_frame_id] = transform_to_matrix(m)
        yield _parse_sample_group(path, rec, msgs, decode_images, objects)


@dataclass
class ShardInfo:
    path: Path
    library: str
    profile: str
    message_count: int
    channels: dict[str, str]  # topic -> schema name
    metadata: dict[str, dict[str, str]]
    scenes: dict[str, dict]


def read_shard_info(path: str | Path) -> ShardInfo:
    """Header, summary, metadata and attached scene specs of a shard (no message data)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            reader = _open_reader(path, f, validate_crcs=False)
            header = reader.get_header()
            summary = reader.get_summary()
            if summary is None:
                raise ShardError("no summary section (truncated or unfinished file)", path)
            channels = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            scenes = {}
            for a in reader.iter_attachments():
                if a.name.startswith("scenes/") and a.name.endswith(".json"):
                    scenes[a.name[len("scenes/") : -len(".json")]] = json.loads(a.data)
            count = summary.statistics.message_count if summary.statistics else 0
            return ShardInfo(path, header.library, header.profile, count, channels, metadata, scenes)
    except ShardError:
        raise
    except FileNotFoundError:
        raise ShardError("shard file is missing", path) from None
    except Exception as exc:
        raise ShardError(f"corrupt shard ({type(exc).__name__}: {exc})", path) from None
