"""The learned detector's one config: saved with the weights, checked at load."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Any

import pytest
import torch

from hil.tracking.learned.detector import LearnedDetector, default_weights
from hil.tracking.learned.detector_config import (
    CONFIG_KEY,
    DETECTOR_CONFIG,
    DetectorConfig,
    FeatureSettings,
    PlacementSettings,
    SecondLookSettings,
    rewrite_after_head,
)
from hil.tracking.learned.train import main as train_main
from hil.tracking.learned.waveforms import FEATURES, PLACE, SCALE, SEARCH
from hil.tracking.sound_speed import SPEED_FIT


def _rewrite(tmp_path: Path, edit: Any) -> Path:
    """A copy of the shipped amplitude_aware weights with `edit(payload)` applied and a matching .sha256."""
    payload = torch.load(default_weights("amplitude_aware"), map_location="cpu", weights_only=True)
    edit(payload)
    path = tmp_path / "edited.pt"
    torch.save(payload, path)
    path.with_name(path.name + ".sha256").write_text(f"{hashlib.sha256(path.read_bytes()).hexdigest()}  {path.name}\n")
    return path


@pytest.mark.parametrize("variant", ["amplitude_aware", "point_source"])
def test_the_shipped_models_carry_this_codes_config_and_load(variant: str) -> None:
    payload = torch.load(default_weights(variant), map_location="cpu", weights_only=True)
    saved = payload[CONFIG_KEY]
    assert saved["version"] == DETECTOR_CONFIG.version
    assert saved["digest"] == DETECTOR_CONFIG.digest()
    assert saved["settings"]["features"]["names"] == list(FEATURES)
    det = LearnedDetector(default_weights(variant), precision="float32")
    assert det.head is not None and det.detector_config == DETECTOR_CONFIG


def test_the_inference_path_reads_its_settings_from_the_config() -> None:
    assert SEARCH is DETECTOR_CONFIG.search and PLACE is DETECTOR_CONFIG.placement
    assert SCALE is DETECTOR_CONFIG.features and DETECTOR_CONFIG.speed_fit is SPEED_FIT


def test_a_changed_setting_in_the_file_is_refused_naming_both_digests(tmp_path: Path) -> None:
    def edit(payload: dict[str, Any]) -> None:
        payload[CONFIG_KEY]["settings"]["placement"]["walk_m"] = 3e-3     # the stored digest left as it was

    path = _rewrite(tmp_path, edit)
    changed = DetectorConfig(placement=dataclasses.replace(PlacementSettings(), walk_m=3e-3))
    with pytest.raises(ValueError) as err:
        LearnedDetector(path, precision="float32")
    message = str(err.value)
    assert str(path) in message
    assert DETECTOR_CONFIG.digest() in message and changed.digest() in message


def test_another_version_is_refused(tmp_path: Path) -> None:
    def edit(payload: dict[str, Any]) -> None:
        payload[CONFIG_KEY]["version"] = DETECTOR_CONFIG.version + 1

    found, expected = DETECTOR_CONFIG.version + 1, DETECTOR_CONFIG.version
    pattern = rf"version {found}, digest [0-9a-f]{{64}} is not this code's version {expected}"
    with pytest.raises(ValueError, match=pattern):
        LearnedDetector(_rewrite(tmp_path, edit), precision="float32")


def test_a_head_without_a_config_is_refused_but_the_network_alone_loads(tmp_path: Path) -> None:
    path = _rewrite(tmp_path, lambda payload: payload.pop(CONFIG_KEY))
    with pytest.raises(ValueError, match=f"no {CONFIG_KEY} .*digest {DETECTOR_CONFIG.digest()}"):
        LearnedDetector(path, precision="float32")
    assert LearnedDetector(path, use_head=False, precision="float32").head is None   # what a head refit loads


def test_every_setting_is_in_the_digest() -> None:
    """A feature's scaling, a placement setting, the speed fit's: each changes the digest; equal configs agree."""
    base = DETECTOR_CONFIG.digest()
    assert DetectorConfig().digest() == base
    variants = [
        DetectorConfig(features=dataclasses.replace(FeatureSettings(), depth_scale_m=11e-3)),
        DetectorConfig(features=dataclasses.replace(FeatureSettings(), names=FEATURES[:-1])),
        DetectorConfig(placement=dataclasses.replace(PlacementSettings(), companion_axial_m=(-8e-3, 1e-3))),
        DetectorConfig(speed_fit=dataclasses.replace(SPEED_FIT, tukey_c=4.0)),
        DetectorConfig(search=dataclasses.replace(DETECTOR_CONFIG.search, radial_m=2.5e-3)),
        DetectorConfig(second_look=SecondLookSettings(threshold=0.15)),
    ]
    digests = {v.digest() for v in variants}
    assert base not in digests and len(digests) == len(variants)
    with pytest.raises(dataclasses.FrozenInstanceError):
        DETECTOR_CONFIG.placement.walk_m = 1.0  # type: ignore[misc]


def _old_speed_fit(payload: dict[str, Any]) -> None:
    """The file as an earlier speed fit left it: that config's settings, version 1."""
    settings = DetectorConfig(version=1, speed_fit=dataclasses.replace(SPEED_FIT, leading_switch_ns=99.0))
    payload[CONFIG_KEY] = settings.saved()


def _switch_in_m_s(payload: dict[str, Any]) -> None:
    """The file as version 4 with a fixed 20 m/s switch left it (every file fine-tuned before the switch
    became a time): its speed fit has `leading_switch_m_s` where this code has `leading_switch_ns`."""
    settings = DetectorConfig().settings()
    speed_fit = dict(settings["speed_fit"])
    del speed_fit["leading_switch_ns"]
    speed_fit["leading_switch_m_s"] = 20.0
    settings["speed_fit"] = speed_fit
    payload[CONFIG_KEY] = {"version": 4, "digest": "", "settings": settings}


def _no_second_look(payload: dict[str, Any]) -> None:
    """The file as version 2 left it: the speed fit as today's, no second look."""
    settings = DetectorConfig(version=2).settings()
    del settings["second_look"]
    payload[CONFIG_KEY] = {"version": 2, "digest": "", "settings": settings}


@pytest.mark.parametrize(("edit", "saved_version"), [(_old_speed_fit, 1), (_no_second_look, 2), (_switch_in_m_s, 4)])
def test_a_change_after_the_head_alone_is_written_into_the_file_and_it_loads(tmp_path: Path, edit: Any,
                                                                             saved_version: int) -> None:
    """The head's fit reads neither the speed fit nor the second look: the weights and head stay, the
    config becomes this code's."""
    path = _rewrite(tmp_path, edit)
    # the load error says what will do: this code's settings written in, not a refit
    with pytest.raises(ValueError, match=f"version {saved_version}, digest.*--after-head-only"):
        LearnedDetector(path, precision="float32")
    before = torch.load(path, map_location="cpu", weights_only=True)
    train_main(["--after-head-only", "--out", str(path)])
    after = torch.load(path, map_location="cpu", weights_only=True)
    assert after[CONFIG_KEY] == DETECTOR_CONFIG.saved()
    assert after["waveform_head"] == before["waveform_head"]
    assert all(torch.equal(after["state_dict"][k], v) for k, v in before["state_dict"].items())
    assert LearnedDetector(path, precision="float32").head is not None        # its new .sha256 matches too


def test_a_file_whose_placement_differs_is_not_rewritten(tmp_path: Path) -> None:
    """Where a setting the head reads differs, only a refit will do: the error names the section."""
    def edit(payload: dict[str, Any]) -> None:
        payload[CONFIG_KEY] = DetectorConfig(
            placement=dataclasses.replace(PlacementSettings(), walk_m=3e-3)).saved()
    path = _rewrite(tmp_path, edit)
    with pytest.raises(ValueError, match=r"refit it \(python -m hil.tracking.learned.train --head-only"):
        LearnedDetector(path, precision="float32")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    original = path.read_bytes()
    with pytest.raises(ValueError, match=r"placement settings are not this code's.*--head-only"):
        rewrite_after_head(path, payload)
    with pytest.raises(SystemExit) as exit_info:
        train_main(["--after-head-only", "--out", str(path)])
    assert exit_info.value.code == 2
    assert path.read_bytes() == original
