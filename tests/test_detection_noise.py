"""The client-side detection noise (``gordon_client.detection_noise``): the paper's
distribution, seeded per episode, recorded frames left as they were."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from gordon_client.detection_noise import MIN_SCALE_FACTOR, DetectionNoise


def frames(n: int = 200) -> list[dict]:
    cube = {"id": "cubeA", "class": "cube_red", "robot": False, "center": [0.1, -0.2, 0.02], "half_extents": [0.02, 0.02, 0.02]}
    hand = {"id": "panda_hand", "class": "robot_link", "robot": True, "center": [0.0, 0.0, 0.3], "half_extents": [0.03, 0.1, 0.02]}
    return [{"episode": "ep", "step": t, "objects": [dict(cube), dict(hand)], "stages": {"grasped": False}} for t in range(n)]


def boxes(episode: list[dict], i: int, field: str) -> np.ndarray:
    return np.array([f["objects"][i][field] for f in episode])


def test_the_noise_has_the_papers_sigmas_on_every_axis():
    noisy = DetectionNoise(seed=3).perturb_episode(frames(4000), "ep")
    shift = boxes(noisy, 0, "center") - np.array([0.1, -0.2, 0.02])
    scale = boxes(noisy, 0, "half_extents") / 0.02
    np.testing.assert_allclose(shift.mean(axis=0), 0.0, atol=0.001)
    np.testing.assert_allclose(shift.std(axis=0), 0.01, rtol=0.05)
    np.testing.assert_allclose(scale.mean(axis=0), 1.0, atol=0.005)
    np.testing.assert_allclose(scale.std(axis=0), 0.05, rtol=0.05)
    # Independent per frame: no correlation between consecutive frames' shifts.
    assert abs(np.corrcoef(shift[:-1, 0], shift[1:, 0])[0, 1]) < 0.06


def test_same_seed_and_episode_same_noise_bit_for_bit_and_others_differ():
    noise = DetectionNoise(seed=7)
    a, b = noise.perturb_episode(frames(), "fresh/ep"), noise.perturb_episode(frames(), "fresh/ep")
    assert a == b
    assert boxes(a, 0, "center").tolist() != boxes(noise.perturb_episode(frames(), "lift_hold/ep"), 0, "center").tolist()
    assert boxes(a, 0, "center").tolist() != boxes(DetectionNoise(seed=8).perturb_episode(frames(), "fresh/ep"), 0, "center").tolist()


def test_recorded_frames_are_not_touched_and_the_rest_of_a_frame_is_kept():
    episode = frames()
    before = copy.deepcopy(episode)
    noisy = DetectionNoise().perturb_episode(episode, "ep")
    assert episode == before
    assert [(f["episode"], f["step"], f["stages"]) for f in noisy] == [(f["episode"], f["step"], f["stages"]) for f in before]
    assert [[{k: o[k] for k in ("id", "class", "robot")} for o in f["objects"]] for f in noisy] == [
        [{k: o[k] for k in ("id", "class", "robot")} for o in f["objects"]] for f in before
    ]


def test_robot_boxes_as_given_leaves_the_other_boxes_noise_the_same():
    every, objects_only = DetectionNoise(seed=1), DetectionNoise(seed=1, robots=False)
    a, b = every.perturb_episode(frames(), "ep"), objects_only.perturb_episode(frames(), "ep")
    assert [f["objects"][1] for f in b] == [f["objects"][1] for f in frames()]
    assert [f["objects"][1] for f in a] != [f["objects"][1] for f in frames()]
    assert [f["objects"][0] for f in a] == [f["objects"][0] for f in b]


def test_extents_stay_positive_however_large_the_scale_sigma():
    noisy = DetectionNoise(center_sigma=0.0, scale_sigma=5.0).perturb_episode(frames(), "ep")
    half = boxes(noisy, 0, "half_extents")
    assert half.min() >= 0.02 * MIN_SCALE_FACTOR - 1e-12 and (half == 0.02 * MIN_SCALE_FACTOR).any()
    np.testing.assert_array_equal(boxes(noisy, 0, "center"), boxes(frames(), 0, "center"))


@pytest.mark.parametrize("field", ["center_sigma", "scale_sigma"])
@pytest.mark.parametrize("value", [-0.01, float("nan"), float("inf")])
def test_a_bad_sigma_is_refused_naming_it(field, value):
    with pytest.raises(ValueError, match=field):
        DetectionNoise(**{field: value})
