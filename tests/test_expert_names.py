"""The expert's preset traits and the scenarios' per-kind tables (issue 21): named variants, logs unchanged."""

from promptdrive.collector.expert import CAREFUL_TRAITS, EXPERT_PRESETS, EXPERT_VERSION, ExpertConfig, ExpertTraits
from promptdrive.collector.scenarios import CROSSER_CLASS, KIND_SPECS, SCENARIO_KINDS, ScenarioDirector


def test_the_logged_preset_holds_its_fields_only():
    """Traits are not fields: the route metadata records the preset as before."""
    assert EXPERT_PRESETS["paper"].to_dict() == {
        "name": "paper", "cruise_speed": 6.5, "limit_share": 0.85, "turn_speed": 4.0, "max_lateral_accel": 2.0,
        "brake_gain": 1.5, "max_jerk": 6.0, "start_decel": 1.5, "curvature_window": 4.0, "version": EXPERT_VERSION}
    assert set(ExpertConfig().to_dict()) == set(EXPERT_PRESETS["paper"].to_dict())


def test_the_paper_preset_drives_as_interfusers_auto_pilot():
    assert EXPERT_PRESETS["paper"].traits == ExpertTraits(False, False, False)
    assert EXPERT_PRESETS["careful"].traits == CAREFUL_TRAITS == ExpertTraits(True, True, True)
    assert ExpertConfig("other").traits == CAREFUL_TRAITS  # any preset not named paper drives as careful


def test_every_scenario_kind_has_a_placement_and_a_starter():
    assert set(KIND_SPECS) == set(SCENARIO_KINDS) == set(ScenarioDirector._STARTERS)
    assert [k for k, spec in KIND_SPECS.items() if spec.at_light] == ["red_light_runner"]
    assert set(CROSSER_CLASS) == {k for k, f in ScenarioDirector._STARTERS.items()
                                  if f is ScenarioDirector._start_crossing}
