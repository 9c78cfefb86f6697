"""Input and target normalisation of the planner (docs/concepts/planner.md): every scale documented here.

One `Normaliser` is fitted on the TRAINING split (never on validation episodes), stored in the checkpoint
(`to_dict`: plain floats and lists, so `torch.load(weights_only=True)` reads it) and applied by the same
functions at training, validation and inference time.

Object history, (B, T=6, F=106) per frame (raw values in SI units, see `object_features`):
    columns 0..5   ego: speed [m/s], speed limit [m/s], lane id (1 = rightmost), left lane available (0/1),
                   right lane available (0/1), lane-change status (signed Travel Assist state:
                   +ta_state when the Travel Assist direction is left, -ta_state when right, 0 in None)
    column 6+5k+j  vehicle k (nearest first), feature j: speed [m/s], x [m] forward, y [m] left (ego
                   frame), lane id, length [m]
    x_norm = (x - mean_f) / std_f with per-FEATURE statistics: the 6 ego features have their own, and each
    of the 5 vehicle features has one mean/std shared by all 20 slots (the slots are a sorted list, not
    distinct quantities). Statistics are over VALID cells only (existing frames, present vehicles) of a
    deterministic subsample of the training rows (at most `max_rows`, evenly spaced). A standard deviation
    below 1e-6 (a constant feature, e.g. a 1-lane track's availability flags) is replaced by 1.
    Invalid cells (absent vehicles, frames before the episode start) are 0 after normalisation and masked.

Targets:
    speed          (v - speed_mean) / speed_std, statistics of future_speed [m/s] (all 5 steps)
    future_points  p / points_scale per axis, scale = RMS of future_xy's x resp. y [m] (floor 0.1 m).
                   Scale only, no shift: the Bezier curve starts at C0 = origin (the ego now), and a
                   Bezier curve commutes with a per-axis scaling, so the loss is evaluated in scaled units
                   and the metrics multiply back to metres.
    car_network    (d - car_network_mean) / car_network_std over the masked (existing) pairs [m]; entries
                   outside the mask are 0 and never read.

Lane-ID images, uint8 -> float32 in [0, 1] by a 256-entry lookup table (`IMAGE_LUT_NAME`):
    0 off-road -> 0.0;  lane value v = 1..253 -> min(v, 6) / 10 (lane 1 = 0.1 ... lane 6+ = 0.6);
    254 ego footprint -> 0.8;  255 other vehicle -> 1.0.
    (A plain uint8 / 255 would squeeze the lane ids 1..3 into 0.004..0.012 next to vehicles at 1.0; the
    table keeps the lanes apart and still lies in [0, 1].) The table itself is stored in the checkpoint.
"""
from __future__ import annotations

import numpy as np

from planner.image_layout import apply_lut, lut_channels_last

N_FRAMES = 6
N_VEHICLES = 20
EGO_FEATURES = ("ego_speed", "speed_limit", "lane_id", "left_available", "right_available", "lane_change_status")
VEHICLE_FEATURES = ("speed", "x", "y", "lane_id", "length")
N_FEATURES = len(EGO_FEATURES) + N_VEHICLES * len(VEHICLE_FEATURES)  # 106
# dataset columns read to build one frame of the object list
OBJECT_COLUMNS = ("ego_speed", "speed_limit", "lane_id", "left_available", "right_available", "ta_state", "ta_dir",
                  "obj_speed", "obj_x", "obj_y", "obj_lane_id", "obj_length")
IMAGE_LUT_NAME = "lane_id_lut_v1"
NORMALISER_VERSION = 1
_CMD_LEFT, _CMD_RIGHT = 1, 2  # hwysim.state.CMD_LEFT / CMD_RIGHT
_STD_FLOOR = 1e-6
_POINTS_SCALE_FLOOR = 0.1  # [m]


def feature_names() -> list[str]:
    """The 106 column names of one object-list frame, in column order."""
    return list(EGO_FEATURES) + [f"vehicle{k}_{f}" for k in range(N_VEHICLES) for f in VEHICLE_FEATURES]


def lane_change_status(ta_state, ta_dir) -> np.ndarray:
    """Signed Travel Assist state: +state when the direction is left, -state when right, 0 otherwise."""
    state = np.asarray(ta_state).astype(np.float32)
    direction = np.asarray(ta_dir)
    sign = np.where(direction == _CMD_LEFT, 1.0, np.where(direction == _CMD_RIGHT, -1.0, 0.0)).astype(np.float32)
    return state * sign


def object_features(columns: dict) -> tuple[np.ndarray, np.ndarray]:
    """Raw (unnormalised) object-list features from the columns of `OBJECT_COLUMNS`.

    columns: name -> array of shape S + () for the ego columns and S + (20,) for the obj_* columns, for any
    leading shape S (e.g. (B, 6) history frames, or (E,) live observations). Returns
    features (S + (106,)) float32 with absent vehicles' cells set to 0, and present (S + (20,)) bool.
    """
    present = np.asarray(columns["obj_lane_id"]) > 0  # S + (20,)
    shape = present.shape[:-1]
    out = np.zeros(shape + (N_FEATURES,), np.float32)
    out[..., 0] = columns["ego_speed"]
    out[..., 1] = columns["speed_limit"]
    out[..., 2] = columns["lane_id"]
    out[..., 3] = columns["left_available"]
    out[..., 4] = columns["right_available"]
    out[..., 5] = lane_change_status(columns["ta_state"], columns["ta_dir"])
    n_ego, n_vf = len(EGO_FEATURES), len(VEHICLE_FEATURES)
    for j, name in enumerate(("obj_speed", "obj_x", "obj_y", "obj_lane_id", "obj_length")):
        out[..., n_ego + j::n_vf] = np.where(present, np.asarray(columns[name], dtype=np.float32), 0.0)
    return out, present


def cell_validity(frame_valid: np.ndarray, present: np.ndarray) -> np.ndarray:
    """S + (106,) bool: which object cells hold real values, from S frame validity and S + (20,) presence."""
    ego = np.broadcast_to(frame_valid[..., None], frame_valid.shape + (len(EGO_FEATURES),))
    vehicle = np.repeat(present & frame_valid[..., None], len(VEHICLE_FEATURES), axis=-1)
    return np.concatenate([ego, vehicle], axis=-1)


def image_lut() -> np.ndarray:
    """(256,) float32 lookup table uint8 lane-ID pixel -> [0, 1] (see the module docstring)."""
    lut = np.minimum(np.arange(256), 6).astype(np.float32) / 10.0
    lut[0] = 0.0
    lut[254] = 0.8
    lut[255] = 1.0
    return lut


class Normaliser:
    """Fitted scales; see the module docstring for every formula. Build with `fit` or `from_dict`."""

    def __init__(self, object_mean, object_std, speed_mean: float, speed_std: float, points_scale,
                 car_network_mean: float, car_network_std: float, lut=None, fitted_rows: int = 0):
        self.object_mean = np.asarray(object_mean, np.float32).reshape(N_FEATURES)
        self.object_std = np.asarray(object_std, np.float32).reshape(N_FEATURES)
        self.speed_mean = float(speed_mean)
        self.speed_std = float(speed_std)
        self.points_scale = np.asarray(points_scale, np.float32).reshape(2)
        self.car_network_mean = float(car_network_mean)
        self.car_network_std = float(car_network_std)
        self.lut = image_lut() if lut is None else np.asarray(lut, np.float32).reshape(256)
        self.fitted_rows = int(fitted_rows)
        if not (np.all(np.isfinite(self.object_std)) and np.all(self.object_std > 0) and self.speed_std > 0
                and np.all(self.points_scale > 0) and self.car_network_std > 0):
            raise ValueError("normalisation scales must be finite and positive")
        self._lut_torch = {}
        self._lut_bf16_bits = None

    # ------------------------------------------------------------------ fitting
    @classmethod
    def fit(cls, dataset, rows, max_rows: int = 50_000) -> "Normaliser":
        """Statistics over a deterministic, evenly spaced subsample of `rows` (the training split)."""
        rows = np.sort(np.asarray(rows, np.int64))
        if rows.size == 0:
            raise ValueError("cannot fit a normaliser on an empty training split")
        if rows.size > max_rows:
            rows = rows[np.linspace(0, rows.size - 1, max_rows).round().astype(np.int64)]
        columns = {name: dataset.take(name, rows) for name in OBJECT_COLUMNS}
        features, present = object_features(columns)  # (n, 106), (n, 20)
        mean = np.zeros(N_FEATURES, np.float64)
        std = np.ones(N_FEATURES, np.float64)
        n_ego = len(EGO_FEATURES)
        for j in range(n_ego):
            mean[j], std[j] = _mean_std(features[:, j])
        vehicles = features[:, n_ego:].reshape(-1, N_VEHICLES, len(VEHICLE_FEATURES))
        for j in range(len(VEHICLE_FEATURES)):
            m, s = _mean_std(vehicles[:, :, j][present])
            mean[n_ego + j::len(VEHICLE_FEATURES)] = m
            std[n_ego + j::len(VEHICLE_FEATURES)] = s
        speed_mean, speed_std = _mean_std(dataset.take("future_speed", rows).ravel())
        xy = dataset.take("future_xy", rows).reshape(-1, 2).astype(np.float64)
        points_scale = np.maximum(np.sqrt(np.mean(xy ** 2, axis=0)), _POINTS_SCALE_FLOOR)
        dist, mask = dataset.car_network(rows)
        cn_mean, cn_std = _mean_std(dist[mask])
        return cls(mean, std, speed_mean, speed_std, points_scale, cn_mean, cn_std, fitted_rows=rows.size)

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict:
        """Plain floats, ints, strings and lists only (checkpoint-safe under weights_only=True)."""
        return {
            "version": NORMALISER_VERSION, "feature_names": feature_names(),
            "object_mean": [float(v) for v in self.object_mean], "object_std": [float(v) for v in self.object_std],
            "speed_mean": self.speed_mean, "speed_std": self.speed_std,
            "points_scale": [float(v) for v in self.points_scale],
            "car_network_mean": self.car_network_mean, "car_network_std": self.car_network_std,
            "image_lut_name": IMAGE_LUT_NAME, "image_lut": [float(v) for v in self.lut],
            "fitted_rows": self.fitted_rows,
        }

    @classmethod
    def from_dict(cls, data: dict) -> "Normaliser":
        if data.get("version") != NORMALISER_VERSION:
            raise ValueError(f"normalisation version {data.get('version')!r}, this planner reads "
                             f"{NORMALISER_VERSION}")
        return cls(data["object_mean"], data["object_std"], data["speed_mean"], data["speed_std"],
                   data["points_scale"], data["car_network_mean"], data["car_network_std"], data["image_lut"],
                   data.get("fitted_rows", 0))

    # ------------------------------------------------------------------ applying (numpy, in the loader)
    def objects(self, features: np.ndarray, valid_cells: np.ndarray) -> np.ndarray:
        """Raw (..., 106) -> normalised float32, 0 where valid_cells (..., 106) is False."""
        out = (features - self.object_mean) / self.object_std
        return np.where(valid_cells, out, 0.0).astype(np.float32)

    def images(self, images_uint8: np.ndarray) -> np.ndarray:
        """uint8 lane-ID images of any shape -> float32 in [0, 1] (one pass, about 1 ns per pixel)."""
        src = np.ascontiguousarray(images_uint8, dtype=np.uint8)
        out = np.empty(src.shape, np.float32)
        apply_lut(src.reshape(-1), self.lut, out.reshape(-1))
        return out

    def images_channels_last(self, images_uint8: np.ndarray) -> np.ndarray:
        """(B, T, H, W) uint8 lane-ID images -> (B, H, W, T) float32 in [0, 1], the same values as `images` laid
        out as the image encoder's channels_last input (planner/precision.py) in the same single pass; the
        training loader hands torch the (B, T, H, W) view of it (permute(0, 3, 1, 2)), so no layout copy."""
        return lut_channels_last(images_uint8, self.lut)

    def speed(self, speed_ms):
        return ((np.asarray(speed_ms, np.float32) - self.speed_mean) / self.speed_std).astype(np.float32)

    def points(self, points_m):
        return (np.asarray(points_m, np.float32) / self.points_scale).astype(np.float32)

    def car_network(self, dist_m, mask):
        out = (np.asarray(dist_m, np.float32) - self.car_network_mean) / self.car_network_std
        return np.where(mask, out, 0.0).astype(np.float32)

    # ------------------------------------------------------------------ torch side (on the device)
    def images_torch(self, images, precision: str = "fp32"):
        """uint8 tensor -> float32 tensor in [0, 1] on the same device (float input: returned as is); the same
        values as `images` (one lookup table).

        precision "bf16" with (B, T, H, W) images on the CPU: bfloat16 in channels_last memory format instead,
        the values of the float32 result cast to bfloat16 (what bf16 autocast does at the first convolution)
        in one pass, so neither the float32 array, the channels_last copy nor autocast's cast is made.
        """
        import torch  # lazy: the numpy side (fit, the loader's arrays, to_dict) works without torch

        if images.dtype != torch.uint8:
            return images
        if images.device.type == "cpu" and precision == "bf16" and images.dim() == 4:
            return self._images_bf16_channels_last(images)
        if images.device.type == "cpu":  # the numba pass: ~1 ns per pixel, against ~2 for indexing with int64
            return torch.from_numpy(self.images(images.numpy()))
        key = str(images.device)
        if key not in self._lut_torch:
            self._lut_torch[key] = torch.from_numpy(self.lut).to(images.device)
        return self._lut_torch[key][images.long()]

    def _images_bf16_channels_last(self, images):
        """(B, T, H, W) uint8 CPU tensor -> (B, T, H, W) bfloat16 view of a (B, H, W, T) array."""
        import torch  # lazy, as in images_torch

        if self._lut_bf16_bits is None:  # (256,) int16: the bit patterns of torch's float32 -> bf16 rounding
            self._lut_bf16_bits = torch.from_numpy(self.lut).to(torch.bfloat16).view(torch.int16).numpy()
        out = lut_channels_last(images.numpy(), self._lut_bf16_bits)  # (B, H, W, T) int16 bf16 bit patterns
        return torch.from_numpy(out).view(torch.bfloat16).permute(0, 3, 1, 2)  # channels_last strides

    def speed_to_ms(self, speed):
        """Normalised speed (tensor or array) -> m/s."""
        return speed * self.speed_std + self.speed_mean

    def points_to_m(self, points):
        """Normalised points / control points (..., 2) -> metres."""
        import torch  # lazy, as in images_torch

        scale = self.points_scale
        if isinstance(points, torch.Tensor):
            scale = torch.as_tensor(scale, dtype=points.dtype, device=points.device)
        return points * scale

    def car_network_to_m(self, values):
        return values * self.car_network_std + self.car_network_mean


def _mean_std(values: np.ndarray) -> tuple[float, float]:
    values = np.asarray(values, np.float64)
    if values.size == 0:
        return 0.0, 1.0
    mean = float(values.mean())
    std = float(values.std())
    return mean, (std if std >= _STD_FLOOR and np.isfinite(std) else 1.0)
