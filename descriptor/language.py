"""The words of driving language v2: how a bearing, a place, a motion, an object and a reason are said.

Templates choose the sentence; these functions give the phrases, so that every template says an object and a
reason the same way (one distance per actor, the action named from the controls) and the lint can check them.
Every number goes through the codec.
"""

from __future__ import annotations

import re

from .codec import NumberCodec
from .facts import AHEAD_BEARINGS, Facts, ObjectFact

BEARING_TEXT = {
    "ahead": "ahead", "front-left": "ahead on the left", "left": "beside me on the left",
    "rear-left": "behind on the left", "behind": "behind", "rear-right": "behind on the right",
    "right": "beside me on the right", "front-right": "ahead on the right",
}
PLACE_TEXT = {
    "same_lane": "in my lane", "left": "in the lane to my left", "right": "in the lane to my right",
    "opposite": "in the opposite lane", "crossing": "on a crossing road", "sidewalk": "on the sidewalk",
    "other": "off my road",
}
WEATHER_TEXT = {
    "clear_noon": "clear weather in daylight", "cloudy": "cloudy weather in daylight",
    "wet": "a wet road in daylight", "rain": "rain in daylight", "fog": "fog in daylight",
    "sunset": "clear weather with a low sun at sunset", "night": "clear weather at night",
}
ON_MY_PATH = frozenset({"same_lane", "crossing"})  # relations whose time to contact the text gives
CONTACT_HORIZON = 10.0  # [s] times to contact beyond this are not given
# Reason leads (the first words of a reason) and the actions they may describe: a reason names what the controls do.
REASON_LEADS = {
    "standing still": {"hold"}, "waiting": {"hold"}, "stopped": {"hold"},
    "braking": {"brake"}, "easing off": {"coast"}, "accelerating": {"accelerate"},
    "keeping": {"keep"}, "following": {"keep"}, "approaching": {"keep", "coast"},
    "moving on": {"keep", "accelerate"}, "passing": {"keep"},  # an overtake at its speed (the expert's "overtake")
}
# An action and the controls it allows: (throttle > 0, brake > 0).
ACTION_CONTROLS = {"hold": (False, True), "brake": (False, True), "coast": (False, False),
                   "accelerate": (True, False), "keep": (True, False)}


def place_of(o: ObjectFact) -> str:
    if o.cls == "pedestrian" and o.relation == "crossing":
        return "on the road"
    return PLACE_TEXT.get(o.relation, PLACE_TEXT["other"])


def motion_text(o: ObjectFact, codec: NumberCodec) -> str:
    """How it moves, said from where it is: nothing ahead of it is 'behind', nothing behind 'crossing'."""
    if o.motion == "stopped":
        return "stopped"
    speed = codec.speed(o.speed)
    ahead = o.bearing in AHEAD_BEARINGS
    beside = o.bearing in ("left", "right")
    if o.motion == "same_direction":
        return f"going my way at {speed}"
    if o.motion == "opposite_direction":
        return f"oncoming at {speed}" if ahead else f"passing the other way at {speed}" if beside else (
            f"moving away at {speed}")
    side = "left" if o.motion == "leftward" else "right"
    if ahead:
        other = "right" if side == "left" else "left"
        return f"crossing from {other} to {side} at {speed}"
    return f"moving to my {side} at {speed}"


def object_name(o: ObjectFact, codec: NumberCodec) -> str:
    """'car ahead at 13.7 m': the class, the bearing and the distance; how every mention of the object starts."""
    return f"{o.cls} {BEARING_TEXT[o.bearing]} at {codec.distance(o.distance)}"


def object_text(o: ObjectFact, codec: NumberCodec, lead: bool = False) -> str:
    """The object as perception describes it: name, place, motion, and the time to contact when it closes in."""
    parts = [object_name(o, codec), place_of(o)]
    if lead:
        parts.append("my lead")
    parts.append(motion_text(o, codec))
    if o.closing_ttc is not None and o.closing_ttc < CONTACT_HORIZON and o.relation in ON_MY_PATH:
        parts.append(f"closing, contact in {codec.time(o.closing_ttc)}")
    return ", ".join(parts)


def reason_text(f: Facts, codec: NumberCodec) -> str:
    """Why the expert acts as it does, led by what its controls do (REASON_LEADS) and naming its cause with the
    same numbers perception gives."""
    a, cause = f.action, f.cause
    target = codec.speed(f.target_speed)
    if cause in ("turn_left", "turn_right"):
        turn = "the left turn ahead" if cause == "turn_left" else "the right turn ahead"
        return {"hold": f"standing still before {turn}", "brake": f"braking for {turn}",
                "coast": f"easing off for {turn}", "accelerate": f"accelerating to {target} for {turn}",
                "keep": f"keeping {target} for {turn}"}[a]
    if cause in ("red_light", "yellow_light", "stop_sign"):
        what = {"red_light": "the red light", "yellow_light": "the yellow light", "stop_sign": "the stop sign"}[cause]
        dist = f.stop_sign_distance if cause == "stop_sign" else f.traffic_light_distance
        where = f"{what} in {codec.distance(dist)}" if dist is not None else f"{what} ahead"
        return {"hold": f"stopped at {what}", "brake": f"braking for {where}", "coast": f"easing off for {where}",
                "accelerate": f"accelerating to {target}, on course to stop for {where}",
                "keep": f"keeping {target}, on course to stop for {where}"}[a]
    if cause in ("follow", "yield"):
        o = next((o for o in f.objects if o.id == f.cause_id), None)
        who = f"the {object_name(o, codec)}" if o is not None else "traffic ahead"
        if cause == "follow" and (o is None or o.cls != "pedestrian"):
            return {"hold": f"waiting behind {who}", "brake": f"braking behind {who}",
                    "coast": f"easing off behind {who}", "accelerate": f"accelerating behind {who}",
                    "keep": f"following {who}"}[a]
        return {"hold": f"waiting for {who} to pass" if o is not None else "waiting for traffic to pass",
                "brake": f"braking to yield to {who}", "coast": f"easing off to yield to {who}",
                "accelerate": f"accelerating; {who} is not in my way yet",
                "keep": f"moving on carefully; {who} is not in my way yet"}[a]
    if cause == "overtake":
        o = next((o for o in f.objects if o.id == f.cause_id), None)
        who = f"the standing {object_name(o, codec)}" if o is not None else "the standing vehicle"
        return {"hold": f"waiting to pass {who}", "brake": f"braking while passing {who}",
                "coast": f"easing off while passing {who}", "accelerate": f"accelerating to pass {who}",
                "keep": f"passing {who}"}[a]
    if cause == "goal":
        where = f"the goal in {codec.distance(f.goal_distance)}" if f.goal_distance is not None else "the goal"
        return {"hold": "stopped at the goal", "brake": f"braking to stop at {where}",
                "coast": f"easing off to stop at {where}",
                "accelerate": f"accelerating to {target}, on course to stop at {where}",
                "keep": f"keeping {target}, on course to stop at {where}"}[a]
    return {"hold": "standing still", "brake": f"braking to {target}", "coast": f"easing off to {target}",
            "accelerate": f"accelerating to {target}", "keep": f"keeping {target}"}[a]


_LEAD = re.compile("|".join(sorted((re.escape(k) for k in REASON_LEADS), key=len, reverse=True)))


def reason_lead(reason: str) -> str | None:
    """The lead of a reason (a key of REASON_LEADS) it starts with, if any."""
    m = _LEAD.match(reason.strip().lower())
    return m.group(0) if m else None


# --- tasks 2 and 3: what a driving model's proposal does, and what is wrong with it -----------------------------
# What a proposal's controls do (an ACTIONS key, facts.action_of), said of the proposal.
PROPOSAL_VERBS = {"hold": "stays stopped", "brake": "brakes", "coast": "rolls on without throttle",
                  "accelerate": "accelerates", "keep": "keeps its speed",
                  "mixed": "presses the throttle and the brake at once"}
INFRACTION_AHEAD = "what it does leads into an infraction within 2 s"  # closed-loop data (evaluator/dagger.py)
STEER_STRAIGHT = 0.02  # |steer| below this steers straight on
WAYPOINT_HORIZON = 3  # the 2 s waypoint: the one the error rule measures


def proposal_action(f: Facts, p, codec: NumberCodec) -> str:
    """What the proposal's controls do, from the controls as the prompt writes them: hold (braking at rest), brake,
    coast or accelerate. Not "keep": that compares with the expert's target speed, which the proposal does not
    know."""
    from promptdrive.common.definitions import STOPPED_SPEED

    throttle, brake = (codec.rounded("control", v) for v in (p.throttle, p.brake))
    if brake > 0 and throttle > 0:  # a regression head does this; the expert never does
        return "mixed"
    if brake > 0:
        return "hold" if f.speed < STOPPED_SPEED else "brake"
    return "accelerate" if throttle > 0 else "coast"


def steer_direction(steer: float) -> str:
    return "straight on" if abs(steer) < STEER_STRAIGHT else "left" if steer > 0 else "right"


def proposal_faults(f: Facts, p, fired: str, codec: NumberCodec) -> list[str]:
    """What is wrong with a driving model's proposal `p` (waypoints, steer, throttle, brake), one clause per part of
    the error rule that fired ("pedal", "steer", "waypoint"; "infraction" in closed-loop data), each said from the
    frame's facts: the proposal's own action against the expert's (with its reason; the pedal further off when
    both act alike), its steer direction against the expert's, its 2 s waypoint against the expert's, and that an
    infraction followed within 2 s (what the log shows happened). No clause puts a number right after a control's
    name, so the codec reads the target's action and nothing else."""
    parts = set(filter(None, fired.split(",")))
    out = []
    steer, throttle, brake = (codec.rounded("control", v) for v in (p.steer, p.throttle, p.brake))  # as the prompt says
    if "pedal" in parts:
        mine = proposal_action(f, p, codec)
        right_throttle, right_brake = codec.rounded("control", f.throttle), codec.rounded("control", f.brake)
        same = {mine, f.action} <= {"hold", "brake"} or {mine, f.action} <= {"accelerate", "keep"}
        if not same:
            out.append(f"it {PROPOSAL_VERBS[mine]} where I should be {reason_text(f, codec)}")
        elif abs(brake - right_brake) >= abs(throttle - right_throttle):  # the pedal that is further off
            how = "too hard" if brake > right_brake else "too softly"
            out.append(f"it brakes {how}: I should be {reason_text(f, codec)}")
        else:
            how = "too hard" if throttle > right_throttle else "too gently"
            out.append(f"it accelerates {how}: I should be {reason_text(f, codec)}")
    if "steer" in parts:
        mine, right = steer_direction(steer), steer_direction(f.steer)
        if mine != right:
            out.append(f"it steers {mine} where the road needs {right}" if right != "straight on"
                       else f"it steers {mine} where the road goes straight on")
        else:
            how = "too much" if abs(steer) > abs(f.steer) else "too little"
            out.append(f"it steers {how} to the {right}")
    if "waypoint" in parts:
        (px, py), (ex, ey) = p.waypoints[WAYPOINT_HORIZON], f.waypoints[WAYPOINT_HORIZON]
        d = codec.distance
        if abs(px - ex) >= abs(py - ey):
            pace = "too far" if px > ex else "too short"
            out.append(f"its path runs {pace}: {d(px)} ahead in 2 s where {d(ex)} is right")
        else:
            side = "left" if py > ey else "right"
            out.append(f"its path ends {d(abs(py - ey))} too far to the {side}")
    if "infraction" in parts:
        out.append(INFRACTION_AHEAD)
    return out


# --- reading a perception sentence back (pd-eval offline scores an LM's against its target's) ----------------------
_NUMBER = r"(-?\d+(?:\.\d+)?)"
_CLASSES = ("car", "truck", "bus", "bicycle", "motorcycle", "pedestrian")
_BEARING_PHRASES = "|".join(sorted(map(re.escape, BEARING_TEXT.values()), key=len, reverse=True))
_OBJECT = re.compile(rf"\b({'|'.join(_CLASSES)}) (?:{_BEARING_PHRASES}) at {_NUMBER} m\b")
_LIGHT = re.compile(rf"\b(red|yellow|green) traffic light in {_NUMBER} m\b")
_STOP = re.compile(rf"\bstop sign in {_NUMBER} m\b")
SCENE_KINDS = ("traffic_light", "stop_sign", "lead_vehicle", "pedestrian", "junction")


def read_scene(text: str) -> dict:
    """What a perception sentence says, by the phrases above (object_text, the target template's light, stop sign
    and junction): per kind of SCENE_KINDS, None where it says none, else what it says of it — the traffic
    light's (state, distance), the stop sign's distance, the lead vehicle's distance (the object marked "my
    lead"), the nearest pedestrian's distance, True for being inside a junction. Only the text before the
    waypoints is read (the action and reason repeat numbers)."""
    scene = re.split(r"waypoints", text, maxsplit=1)[0]
    out: dict = dict.fromkeys(SCENE_KINDS)
    light = _LIGHT.search(scene)
    if light:
        out["traffic_light"] = (light.group(1), float(light.group(2)))
    stop = _STOP.search(scene)
    if stop:
        out["stop_sign"] = float(stop.group(1))
    if "inside a junction" in scene:
        out["junction"] = True
    pedestrians = []
    for part in re.split(r";|\n", scene):
        found = _OBJECT.search(part)
        if not found:
            continue
        if ", my lead" in part and out["lead_vehicle"] is None and found.group(1) != "pedestrian":
            out["lead_vehicle"] = float(found.group(2))
        if found.group(1) == "pedestrian":
            pedestrians.append(float(found.group(2)))
    if pedestrians:
        out["pedestrian"] = min(pedestrians)
    return out
