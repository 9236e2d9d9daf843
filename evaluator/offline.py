"""Open-loop metrics of a driver checkpoint on a corpus split, beside the trivial baselines on the same rows:
waypoint L2 per horizon (0.5, 1, 1.5, 2 s), ADE and FDE, waypoint L1 (the trainer's measure), control L1 and
brake accuracy. Rows whose waypoints all lie past the route's end are left out.

For drivers and LMs alike, the stops: on the split's stopped frames (speed < 0.3 m/s), how often the model's
action drives off (throttle > brake) where the expert's does and where it holds. A stop lasts many frames and ends
in one, so a model can be accurate on nearly every stopped frame and never drive off, which the closed loop then
shows as a car that stays stopped until the route's blocked or timeout ends it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from promptdrive.common.definitions import HORIZONS, STOPPED_SPEED
from promptdrive.common.outputs import read_json_object, write_json_atomic

STOP_ROWS = 32  # an LM answers this many stopped frames of each kind at most (the driver: all of them)


class StopCounts:
    """Stopped frames by what the expert does (drives off, holds) and how many of each the model drives off in."""

    def __init__(self):
        self.frames = {"drive_off": 0, "hold": 0}
        self.model_drives = {"drive_off": 0, "hold": 0}

    @staticmethod
    def kind(expert_throttle: float, expert_brake: float) -> str:
        return "drive_off" if expert_throttle > expert_brake else "hold"

    def room(self, kind: str, limit: int) -> float:
        """How many more frames of `kind` fit under `limit` (0: no limit)."""
        return limit - self.frames[kind] if limit else math.inf

    def add(self, kind: str, throttle: float, brake: float) -> None:
        self.frames[kind] += 1
        self.model_drives[kind] += int(throttle > brake)

    def to_dict(self) -> dict:
        return {k: {"frames": n, "model_drives_off": self.model_drives[k],
                    "share": round(self.model_drives[k] / n, 4) if n else None} for k, n in self.frames.items()}


def format_stops(stops: dict) -> str:
    def part(kind: str, what: str) -> str:
        d = stops[kind]
        share = "" if d["share"] is None else f" ({100 * d['share']:.1f}%)"
        return f"where the expert {what} ({d['frames']} frames) it drives off in {d['model_drives_off']}{share}"
    return f"stopped frames: {part('drive_off', 'drives off')}; {part('hold', 'holds')}"


def offline_metrics(ckpt: str, data: Path, split: str = "validation", max_rows: int = 0, device: str = "cpu",
                    batch_size: int = 16) -> dict:
    import torch

    from promptdrive.trainer.data import DRIVER_COLUMNS, DRIVER_TASKS, CorpusStream, verified_corpus
    from promptdrive.trainer.driver import driven_plan

    from .agents import DriverAgent

    verified_corpus(data, (split,))  # a missing, foreign or damaged corpus is refused here, with a message

    from promptdrive.common.controller import WaypointController

    agent = DriverAgent(ckpt, device)
    stops = StopCounts()
    stream = CorpusStream(data, split, DRIVER_COLUMNS, batch_size, 0, 0.0, agent.preset.encoder.lidar_input,
                          infinite=False, workers=0, tasks=DRIVER_TASKS)  # a frame once, by its task-1 row
    preds: dict[str, list[np.ndarray]] = {}
    labels, controls, true_controls = [], [], []
    rows = 0
    with torch.no_grad():
        for batch in stream:
            valid = (batch["waypoints_valid"] > 0).numpy()
            dev = {k: v.to(agent.device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
            out = agent.model(dev)
            speed = batch["speed"].numpy()[:, None]
            steps = np.arange(1, 5)[None] * 0.5 * speed
            for name, p in (("driver", out["waypoints"].cpu().numpy()),
                            ("cv_straight", np.stack([steps, np.zeros_like(steps)], -1)),
                            ("cv_target", batch["prior"].numpy()), ("cv_route", batch["route_prior"].numpy()),
                            ("stop", np.zeros((len(speed), 4, 2)))):
                preds.setdefault(name, []).append(p[valid])
            driver_waypoints, true_c = driven_plan(out, batch), batch["controls"].numpy()
            for k in np.flatnonzero(speed[:, 0] < STOPPED_SPEED):
                # The plan it drives through a fresh PID, as pd-mine reads its action (closed loop adds the history).
                _, throttle, brake = WaypointController().control(driver_waypoints[k], float(speed[k, 0]))
                stops.add(StopCounts.kind(true_c[k, 1], true_c[k, 2]), throttle, brake)
            labels.append(batch["waypoints"].numpy()[valid])
            controls.append(out["controls"].cpu().numpy()[valid])
            true_controls.append(batch["controls"].numpy()[valid])
            rows += int(valid.sum())
            if max_rows and rows >= max_rows:
                break
    truth = np.concatenate(labels)
    result = {"checkpoint": agent.checkpoint, "data": str(data), "split": split, "rows": int(len(truth)),
              "methods": {}}
    for name, chunks in preds.items():
        p = np.concatenate(chunks)
        l2 = np.linalg.norm(p - truth, axis=-1)  # (N, 4)
        result["methods"][name] = {
            "waypoint_l1": round(float(np.abs(p - truth).mean()), 4),
            "ade": round(float(l2.mean()), 4), "fde": round(float(l2[:, -1].mean()), 4),
            "l2_per_horizon": {f"{h:.1f}s": round(float(v), 4) for h, v in zip(HORIZONS, l2.mean(0))},
        }
    c, t = np.concatenate(controls), np.concatenate(true_controls)
    result["methods"]["driver"]["control_l1"] = round(float(np.abs(c - t).mean()), 4)
    result["methods"]["driver"]["brake_accuracy"] = round(float(((c[:, 2] > 0.5) == (t[:, 2] > 0)).mean()), 4)
    best = min((m for m in result["methods"] if m not in ("driver", "stop")),
               key=lambda m: result["methods"][m]["waypoint_l1"])
    result["best_trivial"] = best
    result["stops"] = stops.to_dict()
    result["driver_over_best_trivial"] = round(result["methods"]["driver"]["waypoint_l1"]
                                               / result["methods"][best]["waypoint_l1"], 4)
    return result


def format_offline(result: dict) -> str:
    lines = [f"{result['split']} rows: {result['rows']}  ({result['data']})",
             f"{'method':<12}{'L1':>8}{'ADE':>8}{'FDE':>8}  L2 at 0.5/1.0/1.5/2.0 s"]
    for name, m in result["methods"].items():
        per = " / ".join(f"{v:.3f}" for v in m["l2_per_horizon"].values())
        lines.append(f"{name:<12}{m['waypoint_l1']:>8.3f}{m['ade']:>8.3f}{m['fde']:>8.3f}  {per}")
    d = result["methods"]["driver"]
    lines.append(f"driver: control L1 {d['control_l1']:.3f}, brake accuracy {100 * d['brake_accuracy']:.1f}%; "
                 f"waypoint L1 {result['driver_over_best_trivial']:.2f}× the best trivial baseline "
                 f"({result['best_trivial']})")
    lines.append(f"driver (its waypoints through the PID) on the {format_stops(result['stops'])}")
    return "\n".join(lines)


OFFLINE_MARK = "pd-eval offline"  # the `written_by` of its --json files: only those are replaced


def write_offline(result: dict, path: Path) -> None:
    write_json_atomic(path, {"written_by": OFFLINE_MARK, **result})


def is_offline_json(path: Path) -> bool:
    record = read_json_object(path)
    return record is not None and record.get("written_by") == OFFLINE_MARK


def perception_scores(pairs: list[tuple[str, str]]) -> dict:
    """How an LM's perception sentences agree with their targets', per kind of language.SCENE_KINDS (both read by
    language.read_scene; the target says what the row's facts hold): precision (of the answers that say one, the
    share whose target says one too), recall (of the targets that say one, the share the answer says), the mean
    |distance error| [m] where both say one, and for the traffic light the share of those with its state right."""
    from promptdrive.descriptor.language import SCENE_KINDS, read_scene

    counts = {k: {"said": 0, "present": 0, "both": 0, "distance_errors": [], "state_right": 0} for k in SCENE_KINDS}
    for answer, target in pairs:
        said, truth = read_scene(answer), read_scene(target)
        for k in SCENE_KINDS:
            c = counts[k]
            c["said"] += said[k] is not None
            c["present"] += truth[k] is not None
            if said[k] is None or truth[k] is None:
                continue
            c["both"] += 1
            if k == "traffic_light":
                c["state_right"] += said[k][0] == truth[k][0]
                c["distance_errors"].append(abs(said[k][1] - truth[k][1]))
            elif k != "junction":
                c["distance_errors"].append(abs(said[k] - truth[k]))
    out = {}
    for k, c in counts.items():
        errors = c["distance_errors"]
        out[k] = {"said": c["said"], "present": c["present"], "both": c["both"],
                  "precision": round(c["both"] / c["said"], 4) if c["said"] else None,
                  "recall": round(c["both"] / c["present"], 4) if c["present"] else None,
                  "distance_error_m": round(float(np.mean(errors)), 3) if errors else None}
        if k == "traffic_light":
            out[k]["state_accuracy"] = round(c["state_right"] / c["both"], 4) if c["both"] else None
    return out


def lm_offline_metrics(ckpt: str, data: Path, split: str = "validation", max_rows: int = 64, device: str = "cpu",
                       batch_size: int = 8, stop_rows: int = STOP_ROWS, max_new_tokens: int | None = None) -> dict:
    """An lm checkpoint's answers to the split's own prompts (greedy, the first `max_rows` rows in corpus order):
    the share the codec reads whole (4 waypoints, steer, throttle, brake), the mean |error| of each field that was
    read, and the waypoint L1 of the readable answers against the expert's; then the stops (the module's
    docstring) on up to `stop_rows` stopped frames of each kind."""
    import torch

    from promptdrive.descriptor.codec import NumberCodec
    from promptdrive.trainer.data import DRIVER_TASKS, LM_COLUMNS, CorpusStream, verified_corpus

    from .lm_agent import MAX_NEW_TOKENS, LMAgent

    verified_corpus(data, (split,))
    agent = LMAgent(ckpt, device, renders=False)  # the split's own prompts
    codec = NumberCodec()
    stream = CorpusStream(data, split, LM_COLUMNS, batch_size, 0, 0.0, agent.preset.encoder.lidar_input,
                          infinite=False, workers=0)
    rows, whole, errors, wp_l1 = 0, 0, {"steer": [], "throttle": [], "brake": [], "waypoints": []}, []
    examples, pairs = [], []

    def answers(batch, picked: list[int] | None = None) -> list[str]:
        """Greedy answers to the batch's rows (or its rows `picked`). The whole batch is encoded: its LiDAR pillars
        are concatenated over the rows, so a row's tokens are only cut out after the encoder."""
        dev = {k: v.to(agent.device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        which = list(range(len(batch["prompt"]))) if picked is None else picked
        joint = agent.model.encoder(dev)[which]
        contexts = [agent.model.context_ids(batch["system"][k], batch["prompt"][k]) for k in which]
        return [agent.tokenizer.decode(ids) for ids in agent.model.generate(contexts, joint,
                                                                            max_new_tokens or MAX_NEW_TOKENS)]

    with torch.no_grad():
        for batch in stream:
            texts = answers(batch)
            truth_wp, truth_c = batch["waypoints"].numpy(), batch["controls"].numpy()
            for k, text in enumerate(texts):
                parsed = codec.parse(text)
                ok = not parsed.missing and not parsed.problems
                whole += ok
                for j, name in enumerate(("steer", "throttle", "brake")):
                    value = getattr(parsed, name)
                    if value is not None:
                        errors[name].append(abs(value - float(truth_c[k, j])))
                if parsed.waypoints is not None and len(parsed.waypoints) == 4:
                    err = float(np.abs(np.array(parsed.waypoints) - truth_wp[k]).mean())
                    errors["waypoints"].append(err)
                    if ok:
                        wp_l1.append(err)
                pairs.append((text, batch["target"][k]))
                if len(examples) < 3:
                    examples.append({"answer": text, "target": batch["target"][k]})
            rows += len(texts)
            if rows >= max_rows:
                break
        # The stops: the split's stopped frames (task-1 rows), up to stop_rows of each kind in corpus order.
        stops = StopCounts()
        for batch in CorpusStream(data, split, LM_COLUMNS, batch_size, 0, 0.0, agent.preset.encoder.lidar_input,
                                  infinite=False, workers=0, tasks=DRIVER_TASKS):
            speed, truth_c = batch["speed"].numpy(), batch["controls"].numpy()
            kinds = [StopCounts.kind(truth_c[k, 1], truth_c[k, 2]) for k in range(len(speed))]
            room = {kind: stops.room(kind, stop_rows) for kind in stops.frames}
            picked = []
            for k in np.flatnonzero(speed < STOPPED_SPEED):
                if room[kinds[k]] > 0:
                    picked.append(int(k))
                    room[kinds[k]] -= 1
            if picked:
                for k, text in zip(picked, answers(batch, picked)):
                    parsed = codec.parse(text)
                    readable = not parsed.missing and not parsed.problems
                    # An unreadable answer brakes, as the lm agent does.
                    stops.add(kinds[k], parsed.throttle if readable else 0.0, parsed.brake if readable else 1.0)
            if all(stops.room(kind, stop_rows) <= 0 for kind in stops.frames):
                break
    return {"checkpoint": agent.checkpoint, "data": str(data), "split": split, "rows": rows, "stops": stops.to_dict(),
            "parse_rate": round(whole / max(rows, 1), 4),
            "field_error": {k: round(float(np.mean(v)), 4) if v else None for k, v in errors.items()},
            "field_read_rate": {k: round(len(v) / max(rows, 1), 4) for k, v in errors.items()},
            "waypoint_l1_readable": round(float(np.mean(wp_l1)), 4) if wp_l1 else None,
            "perception": perception_scores(pairs), "examples": examples}


def format_lm_offline(result: dict) -> str:
    e, r = result["field_error"], result["field_read_rate"]
    lines = [f"{result['split']} rows: {result['rows']}  ({result['data']})",
             f"parse rate (all of 4 waypoints, steer, throttle, brake read): {100 * result['parse_rate']:.1f}%"]
    for name in ("waypoints", "steer", "throttle", "brake"):
        err = "—" if e[name] is None else f"{e[name]:.3f}"
        lines.append(f"  {name:<10} read {100 * r[name]:5.1f}%  mean |error| {err}")
    if result["waypoint_l1_readable"] is not None:
        lines.append(f"waypoint L1 of the readable answers: {result['waypoint_l1_readable']:.3f} m")
    lines.append(f"its own controls on the {format_stops(result['stops'])}")
    lines.append("perception, against the targets' (said / in the target / both; precision, recall, distance "
                 "error):")

    def pct(v):
        return "—" if v is None else f"{100 * v:.0f}%"

    for kind, m in result["perception"].items():
        dist = "" if m["distance_error_m"] is None else f", {m['distance_error_m']:.2f} m"
        state = f", state right {pct(m['state_accuracy'])}" if "state_accuracy" in m else ""
        lines.append(f"  {kind:<14} {m['said']:>4} / {m['present']:>4} / {m['both']:>4}; "
                     f"{pct(m['precision'])}, {pct(m['recall'])}{dist}{state}")
    return "\n".join(lines)
