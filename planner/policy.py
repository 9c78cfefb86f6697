"""The learned planner behind the rollout's policy interface (inference; docs/concepts/planner.md).

Every step the policy stores the observation of every environment in a ring buffer of the last 5 s
(251 steps at 50 Hz). Every `decision_period` seconds (counted from the episode start) it builds, for the
environments due, the same inputs the model was trained on: the object-list history (6 frames at t, t-1 s,
... t-5 s, newest first, zero and masked before the episode start) and the 6 lane-ID images rendered from
the stored poses and object lists (each image is rendered once, as the newest frame of its decision, and
reused for the 5 later decisions that see it); then:
    lane command = the decision layer's request from the lane-change logits at future step 0
                   (planner/decision.py; by default their argmax, transition -> keep), sent once per
                   decision (keep in between, so a busy Travel Assist is not flooded with requests)
    set speed    = predicted speed at future step 0 in m/s, clamped to >= 0, held until the next decision
    last_future_xy = the 5 future points of the predicted Bezier curve [m, ego frame] (for recordings)
"""
from __future__ import annotations


import numpy as np
import torch

from hwysim.raster import IMAGE_COLS, IMAGE_ROWS, render_lane_images
from hwysim.state import CMD_KEEP
from planner.checkpoint import checkpoint_label, load_planner
from planner.decision import DecisionLayer, DecisionSettings
from planner.gap_check import change_is_clear
from planner.right_pass_cap import right_pass_cap
from planner.image_layout import gather_images
from planner.inference import inference_network
from planner.losses import bezier_points, bezier_times
from planner.normalise import OBJECT_COLUMNS, cell_validity, object_features

N_FRAMES = 6
FRAME_STEPS = 50  # 1 s at 50 Hz
RING = (N_FRAMES - 1) * FRAME_STEPS + 1  # steps of history kept
POSE_COLUMNS = ("ego_x", "ego_y", "ego_heading")


class ModelPolicy:
    def __init__(self, model, normaliser, sim, decision_period: float = 0.1, device: str = "cpu",
                 label: str = "model", decision: DecisionSettings | None = None, class_counts=None):
        self.model = model.to(device)
        self.network = inference_network(self.model)  # BatchNorms folded into their convolutions
        self.normaliser = normaliser
        self.sim = sim
        self.device = torch.device(device)
        self.label = label
        self.decision_steps = max(1, int(round(decision_period / sim.params.dt)))
        e = sim.n_envs
        # between the logits and the request; class_counts: the training labels' (4,) counts (its prior)
        self.decision = DecisionLayer(e, decision, class_counts, sim.params.dt)
        self.ring = {}
        self.steps_seen = np.zeros(e, np.int64)
        self.cmd_lane = np.zeros(e, np.int64)
        self.cmd_speed = np.zeros(e)
        self.last_future_xy = np.zeros((e, 5, 2))  # [m] ego frame, from the last decision
        self._times = bezier_times(5).to(self.device)
        # newest-frame images of past decisions, (E, image_slots, 100, 50) uint8, allocated on first use
        self.image_slots = (N_FRAMES - 1) * FRAME_STEPS // self.decision_steps + 1
        self.image_ring = None

    @classmethod
    def from_checkpoint(cls, path, sim, decision_period: float = 0.1, device: str = "cpu",
                        decision: DecisionSettings | None = None, label: str | None = None) -> "ModelPolicy":
        """The planner of checkpoint `path`, labelled `label` (default: planner.checkpoint.checkpoint_label, e.g.
        "swap_aux (runA/best)"), deciding with `decision` (None: the plain argmax)."""
        model, normaliser, data = load_planner(path, map_location=device)
        if label is None:
            label = checkpoint_label(path, data["model_config"].get("variant", "model"))
        return cls(model, normaliser, sim, decision_period, device, label=label, decision=decision,
                   class_counts=data.get("class_counts"))

    def reset(self, env_ids) -> None:
        self.steps_seen[env_ids] = 0
        self.cmd_lane[env_ids] = CMD_KEEP
        self.cmd_speed[env_ids] = self.sim.ego.cmd_speed[env_ids]
        self.last_future_xy[env_ids] = 0.0
        self.decision.reset(env_ids)

    def _store(self, obs) -> None:
        e = self.sim.n_envs
        values = {name: getattr(obs, name) for name in OBJECT_COLUMNS + POSE_COLUMNS}
        if not self.ring:
            self.ring = {name: np.zeros((e, RING) + v.shape[1:], v.dtype) for name, v in values.items()}
        slot = self.steps_seen % RING
        envs = np.arange(e)
        for name, value in values.items():
            self.ring[name][envs, slot] = value

    @torch.inference_mode()
    def act(self, obs):
        self._store(obs)
        running = self.sim.episodes.done == 0
        due = np.flatnonzero(running & (self.steps_seen % self.decision_steps == 0))
        self.cmd_lane[:] = CMD_KEEP
        live = np.flatnonzero(running)
        self.decision.observe(live, obs.ta_state[live], self.steps_seen[live])
        if due.size:
            self._decide(due, obs)
        self.steps_seen[running] += 1
        return self.cmd_lane, self.cmd_speed

    def _render(self, columns: dict, frames) -> np.ndarray:
        """Lane-ID images of columns[...][:, frames]: (B, len(frames), 100, 50) uint8."""
        pick = lambda name: columns[name][:, frames]  # noqa: E731
        flat = lambda name: pick(name).reshape((-1,) + pick(name).shape[2:]).astype(np.float64)  # noqa: E731
        images = render_lane_images(
            self.sim.track, flat("ego_x"), flat("ego_y"), flat("ego_heading"), flat("obj_x"), flat("obj_y"),
            flat("obj_length"), (pick("obj_lane_id") > 0).reshape(-1, 20), threads=1,
        )
        return images.reshape(columns["ego_x"].shape[0], len(frames), IMAGE_ROWS, IMAGE_COLS)

    def _frame_images(self, envs: np.ndarray, t: np.ndarray, frame_valid: np.ndarray, columns: dict) -> np.ndarray:
        """The 6 normalised lane-ID images of each deciding environment, (B, 6, 100, 50) float32 (a frame before
        the episode start is an all-zero image, as in training).

        When a frame interval is a whole number of decision periods (50 steps = 10 x 5 by default), frame k
        (t - k s) was the newest frame of an earlier decision: only frame 0 is rendered, the others come
        from a ring of those renders (the same pixels, 1/6 of the work), gathered and normalised in one pass.
        """
        if FRAME_STEPS % self.decision_steps != 0:
            images = self._render(columns, list(range(N_FRAMES)))  # (B, 6, 100, 50) uint8
            images[~frame_valid] = 0
            return self.normaliser.images(images)
        if self.image_ring is None:
            self.image_ring = np.zeros((self.sim.n_envs, self.image_slots, IMAGE_ROWS, IMAGE_COLS), np.uint8)
        self.image_ring[envs, (t // self.decision_steps) % self.image_slots] = self._render(columns, [0])[:, 0]
        back = FRAME_STEPS * np.arange(N_FRAMES)  # (6,)
        slots = ((t[:, None] - back[None, :]) // self.decision_steps) % self.image_slots  # (B, 6)
        images = np.empty((envs.size, N_FRAMES, IMAGE_ROWS, IMAGE_COLS), np.float32)  # (B, 6, 100, 50)
        gather_images(self.image_ring, envs.astype(np.int64), slots.astype(np.int64), frame_valid,
                      self.normaliser.lut, images)
        return images

    def _decide(self, envs: np.ndarray, obs) -> None:
        t = self.steps_seen[envs]  # (B,) steps since the episode start
        back = FRAME_STEPS * np.arange(N_FRAMES)  # (6,)
        frame_valid = t[:, None] - back[None, :] >= 0  # (B, 6)
        slots = np.where(frame_valid, (t[:, None] - back[None, :]) % RING, t[:, None] % RING)  # (B, 6)
        columns = {name: self.ring[name][envs[:, None], slots] for name in self.ring}  # (B, 6[, 20])
        features, present = object_features(columns)  # (B, 6, 106), (B, 6, 20)
        objects = self.normaliser.objects(features, cell_validity(frame_valid, present))
        images = self._frame_images(envs, t, frame_valid, columns)  # (B, 6, 100, 50) float32, normalised
        batch = {
            "objects": torch.from_numpy(objects).to(self.device),
            "frame_mask": torch.from_numpy(frame_valid).to(self.device),
            "object_mask": torch.from_numpy(present & frame_valid[:, :, None]).to(self.device),
            "images": torch.from_numpy(images).to(self.device),
        }
        out = self.network(**batch)
        logits = out["lane_change"][:, 0, :].cpu().numpy()  # (B, 4) step 0
        clear = lambda command: change_is_clear(command, obs, envs, self.sim.params.ego_length)  # noqa: E731
        self.cmd_lane[envs] = self.decision.decide(envs, logits, t, obs.left_available[envs],
                                                   obs.right_available[envs], is_clear=clear)
        speed = self.normaliser.speed_to_ms(out["speed"][:, 0]).cpu().numpy()
        if self.decision.settings.right_pass_cap:
            p = self.sim.params
            speed = np.minimum(speed, right_pass_cap(obs, envs, p.ego_length, self.sim.track.n_lanes,
                                                     p.congestion_speed, 1.0 / p.acc_speed_gain))
        self.cmd_speed[envs] = np.maximum(speed, 0.0)
        points = bezier_points(self.normaliser.points_to_m(out["bezier"]), self._times)  # (B, 5, 2) [m]
        self.last_future_xy[envs] = points.cpu().numpy()
