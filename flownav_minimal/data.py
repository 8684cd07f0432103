"""GNM / NoMaD trajectory datasets: loading, validation, frame cache and samples.

The on-disk format is the one written by the upstream visualnav-transformer processing
scripts, so datasets processed there load here unchanged::

    <data_folder>/<traj_name>/0.jpg ... (T-1).jpg   frames at 4 Hz
    <data_folder>/<traj_name>/traj_data.pkl         {"position": (T, 2) metres, "yaw": (T,) radians}
                                                    optional "perturbed": (T,) bool (make-sample)
    <split_folder>/traj_names.txt                   one trajectory name per line

Each dataset also has a ``metric_waypoint_spacing`` (metres between consecutive frames) and a
``waypoint_spacing`` ws (frames between context and action steps). :class:`GNMDataset` turns
trajectories into training samples (context frames, goal frame, distance label, robot-frame
actions); the normalisation of actions to [-1, 1] with ``action_stats`` is done by the model.

How bad input is handled (E = error naming the file and problem, S = skipped with
``warnings.warn`` and counted in :meth:`GNMDataset.summary`):

===============================================  ====  =======================================
case                                             what  why / detail
===============================================  ====  =======================================
traj_data.pkl missing or not a pickle            E     the trajectory has no poses
traj_data.pkl needs a global other than numpy's  E     pickles can run code (safe_load_pickle)
position / yaw of different lengths              E     frames and poses would not line up
NaN or inf in position / yaw                     E     the first bad index is named
position not (T, 2), yaw not (T,) or (T, 1)      E
a frame ``t.jpg`` (t < T) missing                E     a hole would shift the time axis
a frame empty (0 bytes) or not decodable         E     same
a grayscale frame                                S     converted to RGB, counted, one warning
frames of odd or differing sizes                 ok    each is centre-cropped to 4:3, resized
trajectory too short for one sample              S     needs (C + H) ws + end_slack + 1 frames
every trajectory of a split too short            E     nothing to train on
traj_names.txt missing or without names          E
traj_names.txt entry without a folder            E     names the entry and the split file
===============================================  ====  =======================================

References: GNM (Shah et al., 2023), ViNT (Shah et al., 2023), NoMaD (Sridhar et al., 2024),
FlowNav (paper ``paper/flownav_paper.tex``).
"""

from __future__ import annotations

import codecs
import hashlib
import json
import math
import os
import pickle
import re
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import yaml

# The image pipeline is defined once, in the model module, and shared with deployment.
from .cli import CommandError
from .model import CROP_ASPECT, crop_and_resize

FRAME_RATE_HZ = 4.0  # GNM datasets are sampled at 4 Hz
INTERPOLATION = cv2.INTER_AREA  # what model.crop_and_resize uses; part of the cache key
_CACHE_FORMAT = 1  # bump when the cache layout or decoding changes


class DatasetError(CommandError, ValueError):
    """A dataset file or setting is invalid; the message names the file and the problem."""


class UnsafePickleError(DatasetError):
    """A pickle asked for a global outside the numeric-numpy allow-list."""


# --------------------------------------------------------------------------------------------
# Restricted unpickling
# --------------------------------------------------------------------------------------------

# The callables numpy itself pickles arrays and scalars with, taken from numpy so they are the
# right ones for this numpy version. Pickles written by numpy 1.x name them under
# ``numpy.core``; numpy 2.x under ``numpy._core``.
_RECONSTRUCT = np.zeros(1).__reduce__()[0]  # numpy.*core.multiarray._reconstruct
_SCALAR = np.float64(0).__reduce__()[0]  # numpy.*core.multiarray.scalar
_FROMBUFFER = np.zeros(1).__reduce_ex__(5)[0]  # numpy.*core.numeric._frombuffer (protocol 5)
_NUMERIC_KINDS = "biufc"  # bool, signed, unsigned, float, complex


def _numeric_dtype(*args: object) -> np.dtype:
    """``numpy.dtype`` restricted to numeric kinds (no object, string or structured dtypes)."""
    dtype = np.dtype(*args)  # type: ignore[call-overload]
    if dtype.kind not in _NUMERIC_KINDS:
        raise UnsafePickleError(f"numpy.dtype {dtype!r} is not numeric")
    return dtype


def _latin1_encode(text: str, encoding: str) -> bytes:
    """``_codecs.encode`` as protocol-2 pickles use it for bytes: latin-1 only."""
    if encoding not in ("latin1", "latin-1"):
        raise UnsafePickleError(f"_codecs.encode with encoding {encoding!r}")
    return codecs.encode(text, encoding)


_ALLOWED_GLOBALS: dict[tuple[str, str], object] = {
    **{(f"numpy.{core}.multiarray", "_reconstruct"): _RECONSTRUCT for core in ("core", "_core")},
    **{(f"numpy.{core}.multiarray", "scalar"): _SCALAR for core in ("core", "_core")},
    **{(f"numpy.{core}.numeric", "_frombuffer"): _FROMBUFFER for core in ("core", "_core")},
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): _numeric_dtype,
    ("_codecs", "encode"): _latin1_encode,  # bytes in protocol-2 pickles
}


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that admits builtin containers, numbers, strings and numeric numpy arrays.

    Plain dicts, lists, tuples, numbers, strings, bools and None need no globals at all; every
    global the pickle names must be in ``_ALLOWED_GLOBALS``, so nothing else can be called.
    """

    def find_class(self, module: str, name: str) -> object:
        try:
            return _ALLOWED_GLOBALS[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"refused global {module}.{name}; only builtin containers, numbers, strings "
                "and numeric numpy arrays may be loaded"
            ) from None


def safe_load_pickle(path: str | Path) -> object:
    """Load a pickle that may only contain data (see :class:`_RestrictedUnpickler`).

    Raises:
        FileNotFoundError: the file does not exist.
        UnsafePickleError: the pickle names a refused global (nothing is called).
        DatasetError: the file is not a readable pickle.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    with path.open("rb") as f:
        try:
            return _RestrictedUnpickler(f).load()
        except UnsafePickleError as err:
            raise UnsafePickleError(f"{path}: {err}") from None
        except Exception as err:  # any unpickling failure means a corrupt file
            raise DatasetError(f"{path}: corrupt pickle ({type(err).__name__}: {err})") from err


# --------------------------------------------------------------------------------------------
# Trajectories
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrajectoryData:
    """The poses of one trajectory folder.

    Attributes:
        folder: the trajectory folder holding ``0.jpg ... (T-1).jpg`` and ``traj_data.pkl``.
        position: (T, 2) float64, metres in the odometry frame.
        yaw: (T,) float64, radians in the odometry frame.
        perturbed: (T,) bool or None: frame t was reached under a perturbation burst of the
            recording expert (a deliberate swerve whose recovery is worth learning, the swerve
            itself not); None when the file has no such key, as in the GNM datasets.
        free_ahead: (T,) float64 or None: metres the robot could have driven straight on from
            frame t before touching an obstacle (make-sample measures it on the scene's map, to
            1 m; a forward range sensor would read it); None when the file has no such key, as
            in the GNM datasets.
    """

    folder: Path
    position: np.ndarray  # (T, 2)
    yaw: np.ndarray  # (T,)
    perturbed: np.ndarray | None = None  # (T,) bool
    free_ahead: np.ndarray | None = None  # (T,) float64, metres

    def __len__(self) -> int:
        return len(self.yaw)

    def image_path(self, t: int) -> Path:
        """Path of frame ``t``."""
        return self.folder / f"{t}.jpg"

    @classmethod
    def load(cls, folder: str | Path) -> TrajectoryData:
        """Load and validate ``<folder>/traj_data.pkl``.

        A yaw of shape (T, 1), which some upstream datasets store, is squeezed to (T,).
        """
        folder = Path(folder)
        path = folder / "traj_data.pkl"
        data = safe_load_pickle(path)
        if not isinstance(data, dict):
            raise DatasetError(f"{path}: expected a dict, got {type(data).__name__}")
        for key in ("position", "yaw"):
            if key not in data:
                raise DatasetError(f"{path}: missing key {key!r} (keys: {sorted(data)})")
        try:
            position = np.asarray(data["position"], dtype=np.float64)
            yaw = np.asarray(data["yaw"], dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise DatasetError(f"{path}: position / yaw are not numeric arrays ({err})") from None
        if yaw.ndim == 2 and yaw.shape[1] == 1:
            yaw = yaw[:, 0]
        if position.ndim != 2 or position.shape[1] != 2:
            raise DatasetError(f"{path}: position must be (T, 2), got {position.shape}")
        if yaw.ndim != 1:
            raise DatasetError(f"{path}: yaw must be (T,), got {yaw.shape}")
        if len(position) != len(yaw):
            raise DatasetError(
                f"{path}: position has {len(position)} poses but yaw has {len(yaw)}"
            )
        if len(yaw) == 0:
            raise DatasetError(f"{path}: trajectory has no poses")
        bad = ~(np.isfinite(position).all(axis=1) & np.isfinite(yaw))
        if bad.any():
            i = int(np.argmax(bad))
            raise DatasetError(
                f"{path}: non-finite pose at index {i}: position {position[i]}, yaw {yaw[i]}"
            )
        perturbed = data.get("perturbed")
        if perturbed is not None:
            perturbed = np.asarray(perturbed)
            if perturbed.shape != yaw.shape or perturbed.dtype != np.bool_:
                raise DatasetError(f"{path}: perturbed must be (T,) = {yaw.shape} bool, got "
                                   f"{perturbed.shape} {perturbed.dtype}")
        free_ahead = data.get("free_ahead")
        if free_ahead is not None:
            try:
                free_ahead = np.asarray(free_ahead, dtype=np.float64)
            except (TypeError, ValueError):
                raise DatasetError(f"{path}: free_ahead is not a numeric array") from None
            if free_ahead.shape != yaw.shape or not np.isfinite(free_ahead).all():
                raise DatasetError(f"{path}: free_ahead must be (T,) = {yaw.shape} finite metres, got "
                                   f"shape {free_ahead.shape}")
        return cls(folder, position, yaw, perturbed, free_ahead)


def write_trajectory(
    folder: str | Path,
    images: Iterable[np.ndarray],
    position: np.ndarray,
    yaw: np.ndarray,
    perturbed: np.ndarray | None = None,
    free_ahead: np.ndarray | None = None,
) -> Path:
    """Write one GNM trajectory: ``<folder>/{t}.jpg`` and ``<folder>/traj_data.pkl``.

    Args:
        folder: trajectory folder, created if needed.
        images: T frames, each (H, W, 3) uint8 RGB (a list, or any iterable such as a generator).
        position: (T, 2) metres.
        yaw: (T,) radians.
        perturbed: optional (T,) bool, stored as traj_data's "perturbed" (see TrajectoryData).
        free_ahead: optional (T,) metres, stored as traj_data's "free_ahead" (see TrajectoryData).

    Returns:
        The trajectory folder.
    """
    folder = Path(folder)
    position = np.asarray(position, dtype=np.float64)
    yaw = np.asarray(yaw, dtype=np.float64)
    if position.ndim != 2 or position.shape[1] != 2 or yaw.shape != (len(position),):
        raise ValueError(
            f"{folder}: need position (T, 2) and yaw (T,), got {position.shape}, {yaw.shape}"
        )
    if perturbed is not None:
        perturbed = np.asarray(perturbed, dtype=bool)
        if perturbed.shape != yaw.shape:
            raise ValueError(f"{folder}: perturbed has shape {perturbed.shape}; yaw has {yaw.shape}")
    if free_ahead is not None:
        free_ahead = np.asarray(free_ahead, dtype=np.float64)
        if free_ahead.shape != yaw.shape:
            raise ValueError(f"{folder}: free_ahead has shape {free_ahead.shape}; yaw has {yaw.shape}")
    folder.mkdir(parents=True, exist_ok=True)
    count = 0
    for t, image in enumerate(images):
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(
                f"{folder}: image {t} must be (H, W, 3) uint8, got {image.shape} {image.dtype}"
            )
        path = folder / f"{t}.jpg"
        if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
            raise OSError(f"{path}: cv2.imwrite failed")
        count += 1
    if count != len(position):
        raise ValueError(f"{folder}: got {count} images for {len(position)} poses")
    record = {"position": position, "yaw": yaw}
    if perturbed is not None:
        record["perturbed"] = perturbed
    if free_ahead is not None:
        record["free_ahead"] = free_ahead
    with (folder / "traj_data.pkl").open("wb") as f:
        pickle.dump(record, f)
    return folder


# --------------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------------


def load_frame(path: str | Path, image_size: tuple[int, int]) -> tuple[np.ndarray, bool]:
    """Decode one frame to RGB, centre-crop to 4:3 and resize to ``image_size`` = (W, H).

    Returns:
        ((H, W, 3) uint8 RGB frame, whether the file was grayscale).

    Raises:
        FileNotFoundError: the file is missing.
        DatasetError: the file is empty or cannot be decoded.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: frame not found")
    raw = np.fromfile(path, dtype=np.uint8)
    if raw.size == 0:
        raise DatasetError(f"{path}: empty image file (0 bytes)")
    image = cv2.imdecode(raw, cv2.IMREAD_UNCHANGED)  # no EXIF rotation, like PIL
    if image is None or image.size == 0:
        raise DatasetError(f"{path}: cannot decode image (corrupt or not an image)")
    if image.dtype != np.uint8:
        raise DatasetError(f"{path}: expected an 8-bit image, got {image.dtype}")
    grayscale = image.ndim == 2 or image.shape[2] == 1
    if grayscale:
        rgb = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    elif image.shape[2] == 4:
        rgb = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    else:
        rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return crop_and_resize(rgb, image_size), grayscale


# --------------------------------------------------------------------------------------------
# Actions
# --------------------------------------------------------------------------------------------


def goal_relative_pose(position: np.ndarray, yaw: np.ndarray, curr: int, goal: int,
                       step_m: float) -> np.ndarray:
    """Where frame ``goal`` was taken, seen from frame ``curr``: (4,) float32, the robot-frame
    (x forward, y left) in units of ``step_m`` metres (one waypoint step) and the cos and sin of
    the heading change. The target of the auxiliary goal-pose head (FlowNavConfig.goal_pose_weight)."""
    c, s = math.cos(yaw[curr]), math.sin(yaw[curr])
    dx, dy = position[goal] - position[curr]
    turn = float(yaw[goal]) - float(yaw[curr])
    return np.array([(c * dx + s * dy) / step_m, (-s * dx + c * dy) / step_m,
                     math.cos(turn), math.sin(turn)], np.float32)


def robot_frame_actions(
    position: np.ndarray,
    yaw: np.ndarray,
    curr: int,
    len_traj_pred: int,
    waypoint_spacing: int,
    metric_waypoint_spacing: float,
) -> np.ndarray:
    """Future waypoints in the robot frame at ``curr``, in units of the waypoint spacing.

    With p = position[curr : curr + len_traj_pred ws + 1 : ws] (the last pose repeated where the
    trajectory ends) and R(-yaw[curr]) the rotation by -yaw[curr]::

        a_k = R(-yaw[curr]) (p_k - p_0) / (metric_waypoint_spacing ws),   k = 1 .. len_traj_pred

    so x points forward and y to the left of the robot.

    Args:
        position: (T, 2) metres.  yaw: (T,) radians.

    Returns:
        (len_traj_pred, 2) float32.
    """
    ws = waypoint_spacing
    idx = np.minimum(curr + ws * np.arange(len_traj_pred + 1), len(position) - 1)
    delta = position[idx] - position[curr]  # (len_traj_pred + 1, 2), world frame
    c, s = np.cos(yaw[curr]), np.sin(yaw[curr])
    local = delta @ np.array([[c, -s], [s, c]])  # rows: (c dx + s dy, -s dx + c dy)
    return (local[1:] / (metric_waypoint_spacing * ws)).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Splits
# --------------------------------------------------------------------------------------------


def read_split(split_folder: str | Path) -> list[str]:
    """Trajectory names listed in ``<split_folder>/traj_names.txt`` (blank lines ignored)."""
    path = Path(split_folder) / "traj_names.txt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: split file not found")
    names = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    if not names:
        raise DatasetError(f"{path}: split lists no trajectories")
    return names


def make_split(
    data_folder: str | Path, out_folder: str | Path, train_fraction: float = 0.8, seed: int = 0
) -> dict[str, list[str]]:
    """Shuffle the trajectories of ``data_folder`` and write train / test splits.

    Trajectories are the sub-folders holding a ``traj_data.pkl``. After a shuffle seeded with
    ``seed``, the first ``int(train_fraction n)`` (but at least one) go to train, the rest to
    test. Writes ``<out_folder>/train/traj_names.txt`` and ``<out_folder>/test/traj_names.txt``.

    Returns:
        {"train": names, "test": names}.
    """
    if not 0.0 < train_fraction <= 1.0:
        raise ValueError(f"train_fraction must be in (0, 1], got {train_fraction}")
    data_folder = Path(data_folder)
    names = sorted(p.parent.name for p in data_folder.glob("*/traj_data.pkl"))
    if not names:
        raise DatasetError(f"{data_folder}: no trajectory folders (with traj_data.pkl)")
    order = np.random.default_rng(seed).permutation(len(names))
    shuffled = [names[i] for i in order]
    n_train = max(1, int(train_fraction * len(names)))
    splits = {"train": shuffled[:n_train], "test": shuffled[n_train:]}
    for split, split_names in splits.items():
        folder = Path(out_folder) / split
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "traj_names.txt").write_text("".join(f"{n}\n" for n in split_names))
    return splits


# --------------------------------------------------------------------------------------------
# Dataset configuration
# --------------------------------------------------------------------------------------------


STEP_M = 0.25  # m per waypoint step that GNM's hyper-parameters assume (recon, sacson: ~0.25 m)


def gnm_waypoint_spacing(frame_spacing: float) -> int:
    """Frames per waypoint step, so that one step is about STEP_M metres, as in GNM's data.

    Upstream's goal range (0-20 steps), context (3 steps back) and action horizon (8 steps)
    assume steps of about 0.25 m. A robot driving 0.2-0.3 m/s and recorded at 4 Hz moves about
    0.05-0.075 m per frame, so a step is several frames (and the robot must then feed the policy
    context frames that far apart: FlowNavConfig.context_spacing).
    """
    if not (frame_spacing > 0 and math.isfinite(frame_spacing)):
        raise ValueError(f"frame spacing {frame_spacing!r} m: must be a positive number")
    return max(1, round(STEP_M / frame_spacing))


@dataclass(frozen=True)
class ActionStats:
    """Per-axis bounds used by the model to map robot-frame action deltas to [-1, 1]."""

    min: tuple[float, float] = (-2.5, -4.0)  # (dx, dy), upstream data_config.yaml
    max: tuple[float, float] = (5.0, 4.0)

    def __post_init__(self) -> None:
        if len(self.min) != 2 or len(self.max) != 2:
            raise ValueError(f"action_stats min and max need 2 values, got {self.min}, {self.max}")
        if not all(math.isfinite(v) for v in (*self.min, *self.max)):
            raise ValueError(f"action_stats must be finite numbers, got min {self.min}, max {self.max}")
        if not all(lo < hi for lo, hi in zip(self.min, self.max)):
            raise ValueError(f"action_stats needs min < max, got min {self.min}, max {self.max}")


@dataclass(frozen=True)
class DatasetSpec:
    """One dataset split: where it lives and how its frames are spaced."""

    name: str
    data_folder: Path  # holds <traj_name>/ folders
    split_folder: Path  # holds traj_names.txt
    metric_waypoint_spacing: float  # metres between consecutive frames
    waypoint_spacing: int = 1  # ws: frames between context / action steps
    negative_mining: bool = True  # offset 0 draws a goal from another trajectory
    end_slack: int = 0  # frames left unused at the end of each trajectory (upstream)
    goals_per_obs: int = 1  # each (trajectory, curr) appears this many times (upstream)
    action_stats: ActionStats = field(default_factory=ActionStats)

    def __post_init__(self) -> None:
        object.__setattr__(self, "data_folder", Path(self.data_folder).expanduser())
        object.__setattr__(self, "split_folder", Path(self.split_folder).expanduser())
        checks = {
            "name": isinstance(self.name, str) and bool(self.name),
            "metric_waypoint_spacing": isinstance(self.metric_waypoint_spacing, (int, float))
            and not isinstance(self.metric_waypoint_spacing, bool)
            and math.isfinite(self.metric_waypoint_spacing)
            and self.metric_waypoint_spacing > 0,
            "waypoint_spacing": _is_int(self.waypoint_spacing) and self.waypoint_spacing >= 1,
            "negative_mining": isinstance(self.negative_mining, bool),
            "end_slack": _is_int(self.end_slack) and self.end_slack >= 0,
            "goals_per_obs": _is_int(self.goals_per_obs) and self.goals_per_obs >= 1,
        }
        for key, ok in checks.items():
            if not ok:
                why = " (a non-empty string)" if key == "name" else ""
                raise ValueError(f"dataset {self.name!r}: invalid {key} {getattr(self, key)!r}{why}")


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


_SPEC_OPTIONAL = ("waypoint_spacing", "negative_mining", "end_slack", "goals_per_obs")
_ENTRY_KEYS = {"data_folder", "train", "test", "metric_waypoint_spacing", *_SPEC_OPTIONAL}
_FOLDER_KEYS = {"name", "metric_waypoint_spacing", "action_stats", *_SPEC_OPTIONAL}
_SPLITS = ("train", "test")


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ValueError(f"{path}: invalid YAML ({' '.join(str(err).split())})") from err
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not a UTF-8 text file ({err.reason} at byte {err.start})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping at the top level")
    return data


def _check_keys(path: Path, where: str, data: dict, allowed: set[str], required: set[str]) -> None:
    for key in data:
        if key not in allowed:
            raise ValueError(f"{path}: unknown key {key!r} in {where} (allowed: {sorted(allowed)})")
    for key in sorted(required):
        if key not in data:
            raise ValueError(f"{path}: missing required key {key!r} in {where}")


def _action_stats(path: Path, value: object) -> ActionStats:
    if not isinstance(value, dict) or set(value) != {"min", "max"}:
        raise ValueError(f"{path}: action_stats must be a mapping with keys 'min' and 'max'")
    try:
        return ActionStats(tuple(map(float, value["min"])), tuple(map(float, value["max"])))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: invalid action_stats: {err}") from err


def _make_spec(path: Path, **kwargs: object) -> DatasetSpec:
    try:
        return DatasetSpec(**kwargs)  # type: ignore[arg-type]
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from err


def load_data_config(path_or_folder: str | Path) -> dict[str, list[DatasetSpec]]:
    """Read dataset specs, per split, from one of two layouts.

    (a) A YAML file with a ``datasets`` mapping, as in the upstream training configs (other
    top-level keys belong to the trainer and are ignored here)::

        datasets:
          recon:
            data_folder: /path/recon           # relative paths are relative to this file
            train: /path/splits/recon/train    # folder with traj_names.txt (train and/or test)
            test: /path/splits/recon/test
            metric_waypoint_spacing: 0.25      # optional here, see below
            waypoint_spacing: 1                # optional, default 1
            negative_mining: True              # optional, default True
            end_slack: 0                       # optional, default 0
            goals_per_obs: 1                   # optional, default 1

    Where an entry has no ``metric_waypoint_spacing`` it is taken from an upstream-style
    ``data_config.yaml`` beside the YAML file (``<name>: {metric_waypoint_spacing: ...}``, plus
    a top-level ``action_stats``), else from ``<data_folder>/data_config.yaml`` (layout b).

    (b) A dataset folder holding ``data_config.yaml`` (keys ``metric_waypoint_spacing``,
    optional ``name`` (default: the folder's name), ``waypoint_spacing``, ``action_stats``,
    ``negative_mining``, ``end_slack``, ``goals_per_obs``) and ``splits/{train,test}/
    traj_names.txt``. Where neither split file exists, a seeded 80/20 split is written there.

    Returns:
        {"train": [DatasetSpec, ...], "test": [DatasetSpec, ...]}.

    Raises:
        ValueError: unknown or missing keys, or invalid values; the message names file and key.
    """
    path = Path(path_or_folder).expanduser()
    if path.is_dir():
        return _load_folder_config(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: data config not found")
    return _load_datasets_yaml(path)


def _load_folder_config(folder: Path) -> dict[str, list[DatasetSpec]]:
    path = folder / "data_config.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: dataset folder has no data_config.yaml")
    config = _read_yaml(path)
    _check_keys(path, "data_config", config, _FOLDER_KEYS, {"metric_waypoint_spacing"})
    split_root = folder / "splits"
    if not any((split_root / s / "traj_names.txt").is_file() for s in _SPLITS):
        make_split(folder, split_root)
    stats = ActionStats()
    if "action_stats" in config:
        stats = _action_stats(path, config["action_stats"])
    options = {k: config[k] for k in _SPEC_OPTIONAL if k in config}
    return {
        split: [
            _make_spec(
                path,
                name=config.get("name", folder.resolve().name),
                data_folder=folder,
                split_folder=split_root / split,
                metric_waypoint_spacing=config["metric_waypoint_spacing"],
                action_stats=stats,
                **options,
            )
        ]
        if (split_root / split / "traj_names.txt").is_file()
        else []
        for split in _SPLITS
    }


def _load_datasets_yaml(path: Path) -> dict[str, list[DatasetSpec]]:
    config = _read_yaml(path)
    if not isinstance(config.get("datasets"), dict) or not config["datasets"]:
        raise ValueError(f"{path}: missing required key 'datasets' (a mapping of dataset names)")
    beside_path = path.parent / "data_config.yaml"
    beside = _read_yaml(beside_path) if beside_path.is_file() and beside_path != path else {}
    specs: dict[str, list[DatasetSpec]] = {split: [] for split in _SPLITS}
    for name, entry in config["datasets"].items():
        where = f"datasets.{name}"
        if not isinstance(entry, dict):
            raise ValueError(f"{path}: {where} must be a mapping")
        _check_keys(path, where, entry, _ENTRY_KEYS, {"data_folder"})
        if not any(split in entry for split in _SPLITS):
            raise ValueError(f"{path}: missing required key 'train' or 'test' in {where}")
        data_folder = _resolve(path, entry["data_folder"])
        spacing, stats = _spacing_and_stats(path, name, entry, beside_path, beside, data_folder)
        options = {k: entry[k] for k in _SPEC_OPTIONAL if k in entry}
        for split in _SPLITS:
            if split in entry:
                specs[split].append(
                    _make_spec(
                        path,
                        name=name,
                        data_folder=data_folder,
                        split_folder=_resolve(path, entry[split]),
                        metric_waypoint_spacing=spacing,
                        action_stats=stats,
                        **options,
                    )
                )
    return specs


def _resolve(config_path: Path, value: object) -> Path:
    """A path from a config file; relative paths are relative to the file's folder."""
    if not isinstance(value, str):
        raise ValueError(f"{config_path}: expected a path string, got {value!r}")
    return (config_path.parent / Path(value).expanduser()).resolve()


def _spacing_and_stats(
    path: Path, name: str, entry: dict, beside_path: Path, beside: dict, data_folder: Path
) -> tuple[object, ActionStats]:
    """metric_waypoint_spacing and action_stats of one entry of a datasets YAML.

    The spacing is the first found in: the entry, ``beside[name]``, the data folder's own
    data_config.yaml. action_stats: ``beside``, then the data folder's config, else the default.
    """
    folder_path = data_folder / "data_config.yaml"
    folder_config = _read_yaml(folder_path) if folder_path.is_file() else {}
    beside_entry = beside.get(name) if isinstance(beside.get(name), dict) else {}
    for source in (entry, beside_entry, folder_config):
        if "metric_waypoint_spacing" in source:
            spacing = source["metric_waypoint_spacing"]
            break
    else:
        raise ValueError(
            f"{path}: missing required key 'metric_waypoint_spacing' in datasets.{name} "
            f"(also looked in {beside_path} and {folder_path})"
        )
    for source, source_path in ((beside, beside_path), (folder_config, folder_path)):
        if "action_stats" in source:
            return spacing, _action_stats(source_path, source["action_stats"])
    return spacing, ActionStats()


# --------------------------------------------------------------------------------------------
# Frame cache
# --------------------------------------------------------------------------------------------


def frame_cache_key(
    image_paths: Sequence[Path], image_size: tuple[int, int], waypoint_spacing: int
) -> str:
    """Hash of everything that changes the cache content (16 hex digits).

    Covers the cache format, image size, crop aspect, interpolation, waypoint spacing, and
    every frame's path, size and modification time (so an edited or replaced jpg, or another
    trajectory list, gives another key).

    Raises:
        FileNotFoundError: a frame is missing (named).
    """
    h = hashlib.sha256()
    settings = {
        "format": _CACHE_FORMAT,
        "image_size": list(image_size),
        "crop_aspect": CROP_ASPECT,
        "interpolation": INTERPOLATION,
        "waypoint_spacing": waypoint_spacing,
    }
    h.update(json.dumps(settings, sort_keys=True).encode())
    for path in image_paths:
        try:
            st = path.stat()
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: frame not found (listed by traj_data.pkl)") from None
        h.update(f"\n{path}\0{st.st_size}\0{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def _progress(items: Sequence[Path], desc: str) -> Iterable[Path]:
    try:
        from tqdm import tqdm
    except ImportError:
        return items
    return tqdm(items, desc=desc, unit="frame", leave=False)


def build_frame_cache(
    image_paths: Sequence[Path], image_size: tuple[int, int], cache_file: Path
) -> dict:
    """Decode every frame into a uint8 ``.npy`` memmap (N, H, W, 3), written atomically.

    The array is filled in ``<cache_file>.tmp<pid>`` and moved into place with ``os.replace``
    only when complete, after a ``.json`` sidecar with the build statistics, so an interrupted
    build never leaves a cache that would be reused.

    Returns:
        The sidecar dict: {"num_frames", "image_size", "grayscale_frames", "first_grayscale"}.
    """
    width, height = image_size
    cache_file.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache_file.with_name(f"{cache_file.name}.tmp{os.getpid()}")
    meta = {"num_frames": len(image_paths), "image_size": [width, height], "grayscale_frames": 0,
            "first_grayscale": None}
    try:
        frames = np.lib.format.open_memmap(
            tmp, mode="w+", dtype=np.uint8, shape=(len(image_paths), height, width, 3)
        )
        for i, path in enumerate(_progress(image_paths, f"caching {cache_file.name}")):
            frames[i], grayscale = load_frame(path, image_size)
            if grayscale:
                meta["grayscale_frames"] += 1
                meta["first_grayscale"] = meta["first_grayscale"] or str(path)
        frames.flush()
        del frames
        _write_json_atomic(cache_file.with_suffix(".json"), meta)
        os.replace(tmp, cache_file)
    finally:
        tmp.unlink(missing_ok=True)
    return meta


def _write_json_atomic(path: Path, data: dict) -> None:
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def _cache_is_valid(cache_file: Path, num_frames: int, image_size: tuple[int, int]) -> bool:
    if not (cache_file.is_file() and cache_file.with_suffix(".json").is_file()):
        return False
    try:
        frames = np.load(cache_file, mmap_mode="r")
    except (ValueError, OSError):
        return False
    width, height = image_size
    return frames.dtype == np.uint8 and frames.shape == (num_frames, height, width, 3)


# --------------------------------------------------------------------------------------------
# The dataset
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SampleRef:
    """Where sample ``i`` of a :class:`GNMDataset` comes from."""

    dataset_index: int
    dataset_name: str
    trajectory: str
    curr: int  # index of the current frame in the trajectory


@dataclass(frozen=True)
class _Trajectory:
    dataset_index: int
    name: str
    data: TrajectoryData
    first_frame: int  # row of frame 0 in its dataset's frame cache


class GNMDataset(torch.utils.data.Dataset):
    """Training samples from one or more GNM datasets, mixed in one index.

    Sample construction (ws = the dataset's waypoint_spacing, C = context_size,
    H = len_traj_pred): for every trajectory with T frames and every
    ``curr`` in ``[C ws, T - end_slack - H ws)`` (so the action window never runs past the end;
    as upstream), repeated ``goals_per_obs`` times:

    - context frames ``curr - C ws, ..., curr - ws, curr`` (oldest first);
    - goal offset ``o`` uniform in ``[min_dist_cat ws, min(max_dist_cat ws, T - curr - 1)]``
      frames; ``o = 0`` with negative mining means a negative: a random frame of another
      trajectory of the same dataset split, distance label ``max_dist_cat`` (a split with one
      trajectory has no negatives, and warns). Otherwise the goal is frame ``curr + o`` and
      the distance label is ``o // ws``;
    - actions from :func:`robot_frame_actions`;
    - ``action_mask = min_action_distance < distance < max_action_distance and not negative``,
      and, unless ``supervise_perturbations``, no frame of the action window is ``perturbed``.

    (Upstream multiplies the offset by ws a second time, which can run past the trajectory for
    ws > 1; here the offset is counted in frames.) The random draws for sample ``i`` come from
    ``numpy.random.default_rng([seed, epoch, i])``: a sample is the same every time it is read
    in an epoch, and :meth:`set_epoch` draws new goals reproducibly.

    Batch layout (per sample; a DataLoader adds a leading B)::

        "obs":           uint8   (3 (C + 1), H_img, W_img)  RGB frames on channels, oldest first
        "goal":          uint8   (3, H_img, W_img)          RGB goal frame
        "actions":       float32 (H, 2)                     robot-frame waypoints / (spacing ws)
        "distance":      float32 ()                         goal distance label, in ws steps
        "action_mask":   float32 ()                         1.0 where the actions are supervised
        "negative":      bool    ()                         goal from another trajectory
        "goal_turn":     float32 ()                         |heading change| current -> goal,
                                                            radians in [0, pi]; pi for a negative
        "goal_pose":     float32 (4,)                       the goal seen from the current frame:
                                                            robot-frame (x, y) / (spacing ws), cos
                                                            and sin of the heading change; zeros
                                                            for a negative
        "dataset_index": int64   ()                         index into ``specs``

    Worked example: a robot drives straight along the world +y axis (yaw = pi/2) at 0.25 m per
    frame, ``position[t] = (0, 0.25 t)``, metric_waypoint_spacing 0.25, ws = 1, H = 8. At
    curr = 3 the window is positions[3:12] = (0, 0.75), (0, 1.0), ..., (0, 2.75). Subtracting
    (0, 0.75) and rotating by -pi/2 turns +y into +x, and dividing by 0.25 gives
    ``actions = [[1, 0], [2, 0], ..., [8, 0]]``. With ws = 2, 0.125 m per frame and curr = 6,
    the window is positions[6:23:2], again 0.25 m apart, and the actions are the same. A goal
    offset of 5 frames gives ``distance = 5`` (ws = 1) and ``action_mask = 1`` (3 < 5 < 20).

    Args:
        specs: one DatasetSpec or several; samples are concatenated in this order.
        context_size: C, past frames besides the current one.
        len_traj_pred: H, predicted waypoints.
        image_size: (W, H) of the returned frames.
        max_dist_cat / min_dist_cat: goal offset range in ws steps; negatives get max_dist_cat.
        min_action_distance / max_action_distance: open interval of distances whose actions
            are supervised.
        supervise_perturbations: also supervise actions whose window holds a frame flagged
            ``perturbed`` (make-sample's deliberate swerves; about half of all 8-step windows at
            its default rate). False: such windows train f_d but not the actions, so the model
            learns the recoveries and not the random swerves. Data without the flag (the GNM
            datasets) are the same either way.
        near_obstacle_repeat / near_obstacle_ahead: a sample whose current frame's recorded
            ``free_ahead`` is at most near_obstacle_ahead metres (an obstacle just in front)
            appears near_obstacle_repeat times in the index, each time with its own goal draw:
            the rare states from which the expert's recoveries start weigh that much more (1:
            every sample once, as upstream; data without free_ahead are unaffected).
        flip_prob: probability that a sample is mirrored left to right (training augmentation;
            0 upstream): every frame flipped along its width, and the waypoints' y and the y and
            heading-change sine of "goal_pose" negated: the same drive in the mirrored scene. It
            doubles the examples of what lies left or right of the robot.
        seed: base seed of the per-sample random draws.
        cache_dir: folder for frame caches; default ``<data_folder>/.flownav_cache``.
    """

    def __init__(
        self,
        specs: DatasetSpec | Sequence[DatasetSpec],
        context_size: int = 3,
        len_traj_pred: int = 8,
        image_size: tuple[int, int] = (96, 96),
        max_dist_cat: int = 20,
        min_dist_cat: int = 0,
        min_action_distance: int = 3,
        max_action_distance: int = 20,
        seed: int = 0,
        cache_dir: str | Path | None = None,
        supervise_perturbations: bool = False,
        flip_prob: float = 0.0,
        near_obstacle_repeat: int = 1,
        near_obstacle_ahead: float = 0.2,
    ) -> None:
        self.specs = [specs] if isinstance(specs, DatasetSpec) else list(specs)
        if not self.specs:
            raise ValueError("GNMDataset needs at least one DatasetSpec")
        if context_size < 0 or len_traj_pred < 1 or not 0 <= min_dist_cat <= max_dist_cat:
            raise ValueError(
                f"invalid sample settings: context_size {context_size}, len_traj_pred "
                f"{len_traj_pred}, min_dist_cat {min_dist_cat}, max_dist_cat {max_dist_cat}"
            )
        self.context_size = context_size
        self.len_traj_pred = len_traj_pred
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.max_dist_cat = max_dist_cat
        self.min_dist_cat = min_dist_cat
        self.min_action_distance = min_action_distance
        self.max_action_distance = max_action_distance
        self.supervise_perturbations = supervise_perturbations
        if not 0.0 <= flip_prob <= 1.0:
            raise ValueError(f"flip_prob {flip_prob}: must be a probability in [0, 1]")
        self.flip_prob = float(flip_prob)
        if isinstance(near_obstacle_repeat, bool) or not isinstance(near_obstacle_repeat, int) \
                or near_obstacle_repeat < 1:
            raise ValueError(f"near_obstacle_repeat {near_obstacle_repeat!r}: must be an integer >= 1")
        if not (isinstance(near_obstacle_ahead, (int, float)) and math.isfinite(near_obstacle_ahead)
                and near_obstacle_ahead >= 0):
            raise ValueError(f"near_obstacle_ahead {near_obstacle_ahead!r}: must be a number of metres >= 0")
        self.near_obstacle_repeat = near_obstacle_repeat
        self.near_obstacle_ahead = float(near_obstacle_ahead)
        self.seed = seed
        self.epoch = 0
        self._cache_dir = None if cache_dir is None else Path(cache_dir)

        self._trajectories: list[_Trajectory] = []
        self._dataset_trajectories: list[range] = []  # per dataset: its trajectory ids
        self._cache_files: list[Path] = []
        self._frames: list[np.ndarray | None] = []  # memmaps, opened lazily per process
        self._stats: list[dict] = []
        for d, spec in enumerate(self.specs):
            self._add_dataset(d, spec)
        self._sample_trajectory, self._sample_curr = self._build_index()
        print(self._summary_line())

    # ---- construction ------------------------------------------------------------------

    def _min_length(self, spec: DatasetSpec) -> int:
        """Fewest frames that give one sample: (C + H) ws + end_slack + 1."""
        return (self.context_size + self.len_traj_pred) * spec.waypoint_spacing + spec.end_slack + 1

    def _load_trajectories(self, spec: DatasetSpec) -> tuple[list[tuple[str, TrajectoryData]], int]:
        """The split's (name, trajectory) pairs long enough for a sample, and how many were not."""
        split_file = spec.split_folder / "traj_names.txt"
        names = read_split(spec.split_folder)
        min_length = self._min_length(spec)
        kept, short = [], []
        for name in names:
            folder = spec.data_folder.resolve() / name
            if not folder.is_dir():
                raise FileNotFoundError(f"{split_file}: entry {name!r} has no folder {folder}")
            data = TrajectoryData.load(folder)
            (kept if len(data) >= min_length else short).append((name, data))
        if short:
            warnings.warn(
                f"{spec.name}: skipped {len(short)} of {len(names)} trajectories shorter than "
                f"{min_length} frames (first: {short[0][1].folder})",
                stacklevel=4,
            )
        if not kept:
            raise DatasetError(
                f"{split_file}: all {len(names)} trajectories are shorter than {min_length} "
                "frames (context + horizon)"
            )
        return kept, len(short)

    def _open_cache(self, spec: DatasetSpec, image_paths: list[Path]) -> tuple[Path, dict, str]:
        """(cache file, its sidecar dict, "reused" or "built") for the dataset's frames."""
        key = frame_cache_key(image_paths, self.image_size, spec.waypoint_spacing)
        cache_dir = self._cache_dir or spec.data_folder.resolve() / ".flownav_cache"
        safe_name = re.sub(r"[^A-Za-z0-9_.-]", "_", spec.name)
        cache_file = cache_dir / f"frames_{safe_name}_{key}.npy"
        if _cache_is_valid(cache_file, len(image_paths), self.image_size):
            return cache_file, json.loads(cache_file.with_suffix(".json").read_text()), "reused"
        return cache_file, build_frame_cache(image_paths, self.image_size, cache_file), "built"

    def _add_dataset(self, d: int, spec: DatasetSpec) -> None:
        kept, skipped = self._load_trajectories(spec)
        ids = range(len(self._trajectories), len(self._trajectories) + len(kept))
        image_paths: list[Path] = []
        for name, data in kept:
            self._trajectories.append(_Trajectory(d, name, data, len(image_paths)))
            image_paths.extend(data.image_path(t) for t in range(len(data)))
        self._dataset_trajectories.append(ids)
        cache_file, meta, status = self._open_cache(spec, image_paths)
        self._cache_files.append(cache_file)
        self._frames.append(None)
        if meta["grayscale_frames"]:
            warnings.warn(
                f"{spec.name}: converted {meta['grayscale_frames']} grayscale frames to RGB "
                f"(first: {meta['first_grayscale']})",
                stacklevel=3,
            )
        if spec.negative_mining and len(ids) < 2:
            warnings.warn(
                f"{spec.name}: negative mining needs two trajectories; offset 0 gives the "
                "current frame as goal instead",
                stacklevel=3,
            )
        self._stats.append(
            {
                "name": spec.name,
                "trajectories": len(kept),
                "skipped_short": skipped,
                "frames": len(image_paths),
                "samples": 0,  # filled by _build_index
                "near_obstacle_samples": 0,  # of them, repeated for near_obstacle_repeat
                "grayscale_frames": meta["grayscale_frames"],
                "cache_file": str(cache_file),
                "cache": status,
            }
        )

    def _build_index(self) -> tuple[np.ndarray, np.ndarray]:
        """(N,) trajectory id and (N,) curr of every sample."""
        trajectory_ids, currs = [], []
        for tid, traj in enumerate(self._trajectories):
            spec = self.specs[traj.dataset_index]
            ws = spec.waypoint_spacing
            end = len(traj.data) - spec.end_slack - self.len_traj_pred * ws
            curr = np.arange(self.context_size * ws, end)
            repeats = np.full(len(curr), spec.goals_per_obs)
            if self.near_obstacle_repeat > 1 and traj.data.free_ahead is not None:
                near = traj.data.free_ahead[curr] <= self.near_obstacle_ahead
                repeats[near] *= self.near_obstacle_repeat
                self._stats[traj.dataset_index]["near_obstacle_samples"] += int(repeats[near].sum())
            curr = np.repeat(curr, repeats)
            trajectory_ids.append(np.full(len(curr), tid))
            currs.append(curr)
            self._stats[traj.dataset_index]["samples"] += len(curr)
        return np.concatenate(trajectory_ids), np.concatenate(currs)

    # ---- public -------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._sample_curr)

    def set_epoch(self, epoch: int) -> None:
        """Draw this epoch's goals (reproducible for a given seed and epoch)."""
        self.epoch = int(epoch)

    def locate(self, i: int) -> SampleRef:
        """Dataset, trajectory and current frame of sample ``i``."""
        traj = self._trajectories[int(self._sample_trajectory[i])]
        return SampleRef(traj.dataset_index, self.specs[traj.dataset_index].name, traj.name,
                         int(self._sample_curr[i]))

    def near_miss_stops(self) -> list[int]:
        """The sample indices (one per frame) whose current frame is where one of make-sample's
        close calls stopped: reached under the perturbation (``perturbed``), at most
        near_obstacle_ahead metres of free space straight ahead (``free_ahead``), and no frame of
        the action window perturbed (unless supervise_perturbations), so that the expert's
        waypoints there are its recovery and nothing else, the actions training supervises.
        [] for data without both flags (the GNM datasets)."""
        stops, seen = [], set()
        for i, (tid, curr) in enumerate(zip(self._sample_trajectory.tolist(), self._sample_curr.tolist())):
            traj = self._trajectories[tid]
            data, ws = traj.data, self.specs[traj.dataset_index].waypoint_spacing
            if (tid, curr) in seen or data.perturbed is None or data.free_ahead is None:
                continue
            seen.add((tid, curr))
            after = self._window_perturbed(data, curr, ws)
            if data.perturbed[curr] and not after[0] and data.free_ahead[curr] <= self.near_obstacle_ahead \
                    and (self.supervise_perturbations or not after.any()):
                stops.append(i)
        return stops

    @property
    def num_trajectories(self) -> int:
        return len(self._trajectories)

    def trajectory(self, tid: int) -> tuple[str, TrajectoryData, np.ndarray, int]:
        """Trajectory ``tid``: (name, its TrajectoryData, its frames (T, H, W, 3) uint8 at the
        dataset's image size, its dataset's waypoint_spacing)."""
        traj = self._trajectories[tid]
        frames = self._frame_array(traj.dataset_index)
        rows = slice(traj.first_frame, traj.first_frame + len(traj.data))
        return traj.name, traj.data, frames[rows], self.specs[traj.dataset_index].waypoint_spacing

    def summary(self) -> dict:
        """Counts per dataset and in total: trajectories, skipped, frames, samples, caches."""
        per_dataset = [dict(s) for s in self._stats]
        totals = {
            key: sum(s[key] for s in per_dataset)
            for key in ("trajectories", "skipped_short", "frames", "samples", "near_obstacle_samples",
                        "grayscale_frames")
        }
        return {"datasets": per_dataset, **totals}

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not 0 <= i < len(self):
            raise IndexError(f"sample {i} out of range for {len(self)} samples")
        traj = self._trajectories[int(self._sample_trajectory[i])]
        curr = int(self._sample_curr[i])
        spec = self.specs[traj.dataset_index]
        ws = spec.waypoint_spacing
        rng = np.random.default_rng([self.seed, self.epoch, i])

        T = len(traj.data)
        hi = min(self.max_dist_cat * ws, T - curr - 1)
        offset = int(rng.integers(min(self.min_dist_cat * ws, hi), hi + 1))
        pool = self._dataset_trajectories[traj.dataset_index]
        negative = offset == 0 and spec.negative_mining and len(pool) > 1
        if negative:
            goal_traj = self._other_trajectory(rng, pool, int(self._sample_trajectory[i]))
            goal_row = goal_traj.first_frame + int(rng.integers(len(goal_traj.data)))
            distance = self.max_dist_cat
            goal_turn = math.pi
            goal_pose = np.zeros(4, np.float32)
        else:
            goal_row = traj.first_frame + curr + offset
            distance = offset // ws
            yaw = traj.data.yaw
            goal_turn = abs(math.remainder(float(yaw[curr + offset]) - float(yaw[curr]), 2 * math.pi))
            goal_pose = goal_relative_pose(traj.data.position, yaw, curr, curr + offset,
                                           ws * spec.metric_waypoint_spacing)

        frames = self._frame_array(traj.dataset_index)
        rows = traj.first_frame + np.arange(curr - self.context_size * ws, curr + 1, ws)
        obs = np.array(frames[rows].transpose(0, 3, 1, 2), order="C")  # (C + 1, 3, H, W)
        goal = np.array(frames[goal_row].transpose(2, 0, 1), order="C")  # (3, H, W)
        actions = robot_frame_actions(
            traj.data.position,
            traj.data.yaw,
            curr,
            self.len_traj_pred,
            ws,
            spec.metric_waypoint_spacing,
        )
        if self.flip_prob and rng.random() < self.flip_prob:  # drawn last: flip_prob 0 changes no draw
            obs, goal = obs[..., ::-1].copy(), goal[..., ::-1].copy()
            actions = actions * np.array([1.0, -1.0], np.float32)
            goal_pose = goal_pose * np.array([1.0, -1.0, 1.0, -1.0], np.float32)
        supervised = self.min_action_distance < distance < self.max_action_distance and not negative
        if supervised and traj.data.perturbed is not None and not self.supervise_perturbations:
            supervised = not self._window_perturbed(traj.data, curr, ws).any()
        return {
            "obs": torch.from_numpy(obs).reshape(-1, *obs.shape[2:]),  # (3 (C + 1), H, W)
            "goal": torch.from_numpy(goal),
            "actions": torch.from_numpy(actions),  # (len_traj_pred, 2)
            "distance": torch.tensor(distance, dtype=torch.float32),
            "action_mask": torch.tensor(float(supervised), dtype=torch.float32),
            "negative": torch.tensor(negative),
            "goal_turn": torch.tensor(goal_turn, dtype=torch.float32),
            "goal_pose": torch.from_numpy(goal_pose),  # (4,) x, y, cos, sin; zeros for a negative
            "dataset_index": torch.tensor(traj.dataset_index, dtype=torch.int64),
        }

    # ---- helpers ------------------------------------------------------------------------

    def _window_perturbed(self, data: TrajectoryData, curr: int, ws: int) -> np.ndarray:
        """The ``perturbed`` flags of the frames after ``curr`` up to its action window's last."""
        return data.perturbed[curr + 1 : curr + self.len_traj_pred * ws + 1]

    def _other_trajectory(self, rng: np.random.Generator, pool: range, tid: int) -> _Trajectory:
        """A uniformly chosen trajectory of ``pool`` other than ``tid``."""
        k = int(rng.integers(len(pool) - 1))
        return self._trajectories[pool[k + (k >= pool.index(tid))]]

    def _frame_array(self, d: int) -> np.ndarray:
        """(N, H, W, 3) uint8 memmap of dataset ``d``, opened on first use in each process."""
        if self._frames[d] is None:
            self._frames[d] = np.load(self._cache_files[d], mmap_mode="r")
        return self._frames[d]

    def __getstate__(self) -> dict:
        """Pickle (for DataLoader workers) without the memmaps; each worker reopens them."""
        state = self.__dict__.copy()
        state["_frames"] = [None] * len(self._frames)
        return state

    def _summary_line(self) -> str:
        s = self.summary()
        caches = [d["cache"] for d in s["datasets"]]
        return (
            f"GNMDataset: {len(self.specs)} dataset(s), {s['trajectories']} trajectories "
            f"({s['skipped_short']} skipped as too short), {s['frames']} frames, "
            f"{s['samples']} samples"
            + (f" ({s['near_obstacle_samples']} of them near an obstacle, each repeated "
               f"{self.near_obstacle_repeat}x)" if self.near_obstacle_repeat > 1 else "")
            + f", {s['grayscale_frames']} grayscale frames converted; "
            f"caches built {caches.count('built')}, reused {caches.count('reused')}"
        )
