"""The base driving model: the joint token encoder, then a small transformer decoder whose queries (one per
waypoint, one for the controls, one for the uncertainty) read the joint tokens, conditioned on the ego's speed, the
route command and the far target point (as InterFuser's and TransFuser's inputs)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from promptdrive.common.definitions import N_WAYPOINTS

from .data import AFFORDANCE_CAUSES, AFFORDANCE_DISTANCES, AFFORDANCE_FLAGS, COMMAND_SLOTS
from .encoder import JointTokenEncoder
from .presets import EncoderConfig

SPEED_SCALE = 10.0  # [m/s] speeds are fed to the network divided by this (with residual_prior)
# The target-speed head's classes [m/s] (encoder.target_speed_head): a speed is two-hot between its neighbours, so
# that the expected class is the speed; the expert's cruise tops out at 14.
TARGET_SPEED_BINS = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0)
HOLD_SHARE = 0.5  # the agent holds where the head gives the 0 m/s class at least this share
STOOD_SCALE_S = 2.0  # [s] the head reads the time stood as a share of this, at most 1 (the stop-sign wait is 1 s)


class DrivingModel(nn.Module):
    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        d = cfg.token_dim
        self.encoder = JointTokenEncoder(cfg)
        self.command = nn.Embedding(COMMAND_SLOTS, d)
        # speed, far target x, y (and, with residual_prior, the last control's steer, throttle, brake)
        self.measurements = nn.Sequential(nn.Linear(6 if cfg.residual_prior else 3, d), nn.ReLU(), nn.Linear(d, d))
        self.affordance_head = (nn.Linear(d, len(AFFORDANCE_CAUSES) + len(AFFORDANCE_FLAGS)
                                          + len(AFFORDANCE_DISTANCES)) if cfg.affordance_head else None)
        # A query per waypoint, the controls, the uncertainty (and the affordances).
        self.queries = nn.Parameter(torch.zeros(N_WAYPOINTS + 2 + int(cfg.affordance_head), d))
        layer = nn.TransformerDecoderLayer(d, cfg.encoder_heads, 4 * d, cfg.dropout, batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, 2)
        self.waypoint_head = nn.Linear(d, 2)  # a step from the previous waypoint
        self.control_head = nn.Linear(d, 3)
        self.uncertainty_head = nn.Linear(d, 1)
        nn.init.trunc_normal_(self.queries, std=0.02)
        self.residual_prior = cfg.residual_prior
        self.last_control_input = cfg.last_control_input
        if self.residual_prior:
            # The kinematic path: the residual over the prior that speed, last control, target point and command
            # alone explain (most of the waypoints' error is how the car speeds up or slows down), learned fast;
            # the tokens' path starts at zero and adds what perception explains on top.
            self.kinematics = nn.Sequential(nn.Linear(6, d), nn.ReLU(), nn.Linear(d, d), nn.ReLU(),
                                            nn.Linear(d, N_WAYPOINTS * 2))
            self.kinematics_command = nn.Embedding(COMMAND_SLOTS, d)
            nn.init.zeros_(self.waypoint_head.weight)
            nn.init.zeros_(self.waypoint_head.bias)
        self.stood_input = cfg.stood_input
        if cfg.target_speed_head:
            # Its own query and decoder layer: the main decoder's queries carry the speed, and its self-attention
            # would hand it over.
            self.speed_query = nn.Parameter(torch.zeros(1, d))
            nn.init.trunc_normal_(self.speed_query, std=0.02)
            self.speed_command = nn.Embedding(COMMAND_SLOTS, d)
            self.speed_condition = nn.Sequential(nn.Linear(3, d), nn.ReLU(), nn.Linear(d, d))
            layer = nn.TransformerDecoderLayer(d, cfg.encoder_heads, 4 * d, cfg.dropout, batch_first=True,
                                               norm_first=True)
            self.speed_decoder = nn.TransformerDecoder(layer, 1)
            self.speed_head = nn.Linear(d, len(TARGET_SPEED_BINS))
        else:
            self.speed_head = None

    def measured(self, batch: dict) -> torch.Tensor:
        """The measurements as the network reads them: (B, 3) speed and target point, or with residual_prior (B, 6)
        normalised speed, target point and the last control."""
        if not self.residual_prior:
            return torch.stack([batch["speed"], batch["far_target"][:, 0] / 50, batch["far_target"][:, 1] / 50], 1)
        last = batch["last_control"] if self.last_control_input else torch.zeros_like(batch["last_control"])
        return torch.cat([torch.stack([batch["speed"] / SPEED_SCALE, batch["far_target"][:, 0] / 50,
                                       batch["far_target"][:, 1] / 50], 1), last], 1)

    def condition(self, batch: dict) -> torch.Tensor:
        return self.command(batch["command"]) + self.measurements(self.measured(batch))

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        tokens = self.encoder(batch)
        queries = self.queries[None] + self.condition(batch)[:, None]
        h = self.decoder(queries, tokens)
        waypoints = torch.cumsum(self.waypoint_head(h[:, :N_WAYPOINTS]), 1)
        if self.residual_prior:
            m = self.measured(batch)
            k = self.kinematics[1:](self.kinematics[0](m) + self.kinematics_command(batch["command"]))
            waypoints = waypoints + batch["prior"] + k.view(-1, N_WAYPOINTS, 2)
        c = self.control_head(h[:, N_WAYPOINTS])
        controls = torch.stack([torch.tanh(c[:, 0]), torch.sigmoid(c[:, 1]), torch.sigmoid(c[:, 2])], 1)
        out = {"waypoints": waypoints, "controls": controls,
               "uncertainty_logit": self.uncertainty_head(h[:, N_WAYPOINTS + 1])[:, 0]}
        if self.speed_head is not None:
            stood = (batch["stood"] / STOOD_SCALE_S).clamp(max=1.0) * float(self.stood_input)
            seen = torch.stack([batch["far_target"][:, 0] / 50, batch["far_target"][:, 1] / 50, stood], 1)
            query = self.speed_query[None] + (self.speed_command(batch["command"])
                                              + self.speed_condition(seen))[:, None]
            out["target_speed_logits"] = self.speed_head(self.speed_decoder(query, tokens)[:, 0])
        if self.affordance_head is not None:
            a = self.affordance_head(h[:, N_WAYPOINTS + 2])
            n, m = len(AFFORDANCE_CAUSES), len(AFFORDANCE_CAUSES) + len(AFFORDANCE_FLAGS)
            out["cause_logits"], out["affordance_logits"] = a[:, :n], a[:, n:m]
            out["affordance_distances"] = torch.sigmoid(a[:, m:])  # shares of AFFORDANCE_REACH_M
        return out


def driver_loss(out: dict, batch: dict, waypoint_weight: float = 1.0, control_weight: float = 0.5,
                uncertainty_weight: float = 0.1, keyframe_weight: float = 1.0,
                affordance_weight: float = 0.5, reacting_weight: float = 1.0,
                target_speed_weight: float = 1.0,
                affordance_positive_weight: float = 1.0) -> tuple[torch.Tensor, dict[str, float]]:
    """L1 on the valid waypoints and on the controls, binary cross-entropy on the uncertainty label where the row
    has one (task 1 rows do not). A keyframe row (data.is_keyframe) counts `keyframe_weight` times in the L1s, a
    row where the expert reacts to something (data.REACTING_CAUSES) `reacting_weight` times (both: the product). With
    an affordance head: + `affordance_weight` × (cross-entropy of the cause + BCE of the flags, a positive flag
    counted `affordance_positive_weight` times) where labelled; with a target-speed head: + `target_speed_weight` ×
    its cross-entropy."""
    valid = batch["waypoints_valid"] > 0
    wp = (out["waypoints"] - batch["waypoints"]).abs().mean((1, 2))
    if keyframe_weight == 1.0 and reacting_weight == 1.0:
        wp_l1 = wp[valid].mean() if valid.any() else wp.sum() * 0
        ctl_l1 = (out["controls"] - batch["controls"]).abs().mean()
    else:
        weight = 1.0 + (keyframe_weight - 1.0) * batch["keyframe"]
        if reacting_weight != 1.0:
            weight = weight * (1.0 + (reacting_weight - 1.0) * batch["reacting"])
        wp_l1 = (wp * weight)[valid].sum() / weight[valid].sum() if valid.any() else wp.sum() * 0
        ctl_l1 = ((out["controls"] - batch["controls"]).abs().mean(1) * weight).sum() / weight.sum()
    labelled = batch["uncertainty"] >= 0
    unc = (F.binary_cross_entropy_with_logits(out["uncertainty_logit"][labelled], batch["uncertainty"][labelled])
           if labelled.any() else out["uncertainty_logit"].sum() * 0)
    loss = waypoint_weight * wp_l1 + control_weight * ctl_l1 + uncertainty_weight * unc
    parts = {"waypoint_l1": float(wp_l1.detach()), "control_l1": float(ctl_l1.detach()),
             "uncertainty_bce": float(unc.detach()) + 0.0}
    if "target_speed_logits" in out:
        speed_ce = target_speed_loss(out, batch)
        loss = loss + target_speed_weight * speed_ce
        parts["target_speed_ce"] = float(speed_ce.detach())
    if "cause_logits" in out:
        aff = affordance_loss(out, batch, affordance_positive_weight)
        loss = loss + affordance_weight * aff
        parts["affordance"] = float(aff.detach())
    return loss, parts


def target_speed_classes(speed: torch.Tensor) -> torch.Tensor:
    """(B, len(TARGET_SPEED_BINS)) two-hot: each speed split between the two classes beside it (clipped to the
    bins' range), so that the classes' expected speed is the speed."""
    bins = torch.tensor(TARGET_SPEED_BINS, device=speed.device)
    v = speed.clamp(bins[0], bins[-1])
    upper = torch.searchsorted(bins, v, right=True).clamp(1, len(bins) - 1)
    low, high = bins[upper - 1], bins[upper]
    share = (v - low) / (high - low)
    out = torch.zeros(len(v), len(bins), device=speed.device)
    out.scatter_(1, (upper - 1)[:, None], (1 - share)[:, None])
    out.scatter_add_(1, upper[:, None], share[:, None])
    return out


def target_speed_loss(out: dict, batch: dict) -> torch.Tensor:
    """Cross-entropy of the target-speed head against the two-hot classes of the expert's target speed."""
    return F.cross_entropy(out["target_speed_logits"], target_speed_classes(batch["target_speed"]))


def target_speed_of(logits: torch.Tensor, bins: tuple = TARGET_SPEED_BINS) -> tuple[torch.Tensor, torch.Tensor]:
    """(the expected target speed [m/s], the first class's share) of the head's logits over `bins`."""
    p = torch.softmax(logits, -1)
    return p @ torch.tensor(bins, device=logits.device), p[:, 0]


def driven_plan(out: dict, batch: dict, go_on: np.ndarray | None = None,
                head_decides_below: float | None = None) -> np.ndarray:
    """(B, 4, 2) the waypoints the agent drives: the model's own, or with a target-speed head:

    - a hold where the head's 0 m/s class has HOLD_SHARE or more;
    - below `head_decides_below` [m/s] (at a standstill, and pulling away, where the waypoints, reading the
      speed, are the copycat's: they keep whatever speed the car has), the waypoints' path at the head's speed
      (common.controller.plan_at_speed; along the target point's direction where the path is too short to have
      one): the head decides the drive-off;
    - faster, the waypoints no faster than the head's speed (common.controller.capped_plan): both can slow it.

    The rows `go_on` marks (a stop sign's stop is over) drive off at the speed of the head's moving classes."""
    from promptdrive.common.controller import HEAD_DECIDES_BELOW, capped_plan, plan_at_speed
    from promptdrive.common.definitions import STOPPED_SPEED

    below = max(HEAD_DECIDES_BELOW if head_decides_below is None else head_decides_below, STOPPED_SPEED)

    waypoints = out["waypoints"].float().cpu().numpy()
    if "target_speed_logits" not in out:
        return waypoints
    logits = out["target_speed_logits"].float()
    speed, hold = (t.cpu().numpy() for t in target_speed_of(logits))
    moving, _ = target_speed_of(logits[:, 1:], TARGET_SPEED_BINS[1:])
    far, ego_speed = batch["far_target"].float().cpu().numpy(), batch["speed"].float().cpu().numpy()
    plans = []
    for k in range(len(waypoints)):
        norm = float(np.hypot(*far[k]))
        direction = far[k] / norm if norm > 1.0 else np.array([1.0, 0.0])
        if go_on is not None and go_on[k]:
            plans.append(plan_at_speed(waypoints[k], float(moving[k]), direction))
        elif hold[k] >= HOLD_SHARE:
            plans.append([(0.0, 0.0)] * len(waypoints[k]))
        elif ego_speed[k] < below:
            plans.append(plan_at_speed(waypoints[k], float(speed[k]), direction))
        else:
            plans.append(capped_plan(waypoints[k], float(speed[k])))
    return np.asarray(plans, dtype=np.float32)


def affordance_loss(out: dict, batch: dict, positive_weight: float = 1.0) -> torch.Tensor:
    """Cross-entropy of the cause plus BCE of the flags (a set flag counted `positive_weight` times) plus L1 of the
    distances (shares of their reach), over the rows (and flags, distances) that have labels."""
    cause, flags = batch["cause"], batch["affordances"]
    labelled, known = cause >= 0, flags >= 0
    ce = F.cross_entropy(out["cause_logits"][labelled], cause[labelled]) if labelled.any() else \
        out["cause_logits"].sum() * 0
    if known.any():
        weight = 1.0 + (positive_weight - 1.0) * flags[known]
        bce = (F.binary_cross_entropy_with_logits(out["affordance_logits"][known], flags[known], reduction="none")
               * weight).sum() / weight.sum()
    else:
        bce = out["affordance_logits"].sum() * 0
    distances, set_ = batch["affordance_distances"], batch["affordance_distances"] >= 0
    l1 = F.l1_loss(out["affordance_distances"][set_], distances[set_]) if set_.any() else \
        out["affordance_distances"].sum() * 0
    return ce + bce + l1
