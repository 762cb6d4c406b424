"""The furnished lab: its detector is chosen by the caller, and the benchmark's hallucinating one
reports joints hidden behind furniture where the default lets the 0.30 threshold drop them."""

from __future__ import annotations

import numpy as np
from shared_data import needs_lab

from edge_client.sim.furniture import HALLUCINATING_DETECTOR, FurnishedLab
from edge_client.sim.observe import NoiseModel


def _hidden_joint_confidences(world: FurnishedLab) -> np.ndarray:
    out = []
    for k in range(0, 90, 15):
        for cid in world.cameras:
            obs = world.observe(cid, 25.0 + k / 30, k)
            for cand, pid in zip(obs.candidates, obs.candidate_person_ids, strict=True):
                if pid < 0:
                    continue
                gi = int(np.flatnonzero(obs.gt_person_ids == pid)[0])
                out += np.asarray(cand.conf)[:, 0][obs.gt_occluded[gi]].tolist()
    return np.asarray(out)


@needs_lab
def test_occluded_joints_pass_the_part_threshold_only_with_the_hallucinating_detector() -> None:
    default = FurnishedLab(4, 0)
    hallucinating = FurnishedLab(4, 0, noise=HALLUCINATING_DETECTOR)
    assert hallucinating.noise is HALLUCINATING_DETECTOR and default.noise == NoiseModel()
    c_default, c_halluc = _hidden_joint_confidences(default), _hidden_joint_confidences(hallucinating)
    assert c_default.size > 50 and c_halluc.size > 50
    assert (c_default >= 0.30).mean() < 0.15
    assert (c_halluc >= 0.30).mean() > 0.8
