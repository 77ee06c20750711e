"""Exploration of what the data never showed (issue 12): the face of an object never pushed,
a chain push the discovery attached one link too low, and the refit that makes a new push
direction reach the planner.  Constructed data sets only: no learn."""
from types import SimpleNamespace

import numpy as np

from planshift.modes.discovery import ModeDiscovery


class _Discovered:
    """What :func:`planshift.learning.links.direct_links` reads of a mode discovery, as family
    scene 25 ended: hand [0, 1], box [2], disc [3]; the disc attached to the hand (three steps of
    the hand pushing it with the box still), while the box pushed it on in 40 steps."""

    groups_ = [[0, 1], [2], [3]]
    pushers_ = [None, 0, 0]
    mode_groups_ = [[0], [0, 1], [0, 2], [0, 1, 2]]
    mode_counts_ = [1000, 150, 3, 40]

    def __init__(self, box_moves: float):
        rng = np.random.default_rng(0)
        self.steps = {}
        for mode, gs in enumerate(self.mode_groups_):
            n = self.mode_counts_[mode]
            step = np.zeros((n, 4))
            step[:, :2] = rng.normal(0, 0.02, (n, 2))
            if 1 in gs:
                step[:, 2] = 0.02 * (box_moves if 2 in gs else 1.0)
            if 2 in gs:
                step[:, 3] = 0.02
            self.steps[mode] = step

    def mode_data(self, mode):
        return {"y_prev": np.zeros_like(self.steps[mode]), "y": self.steps[mode]}

    def mode_of_groups(self, gs):
        return next((m for m, g in enumerate(self.mode_groups_) if sorted(g) == sorted(gs)), None)


def test_a_chain_push_through_an_object_attached_too_low_is_a_through_link():
    from planshift.learning.links import direct_links

    # the box moved as far as the disc: it pushed it on (box → disc); not the reverse, which would
    # start from the hand's mode with the disc (3 steps against the box's 150)
    assert direct_links(_Discovered(box_moves=1.0)) == [(1, 2, 3)]
    # the box stood still while the disc moved: that set is not the box pushing it
    assert direct_links(_Discovered(box_moves=0.1)) == []


def test_a_boundary_is_refitted_when_a_new_push_direction_has_contacts():
    from planshift.learning.protocol import NEW_FACE, _new_direction

    up = SimpleNamespace(contact_dv=np.full((30, 1), 0.02))
    y_prev = np.zeros((40, 2))
    y = np.zeros((40, 2))
    y[:30, 1] = 0.02
    ups = np.ones(40, bool)
    y[30:30 + NEW_FACE - 1, 1] = -0.02  # one short of a new face: keep the fit
    assert not _new_direction(up, {"y": y, "y_prev": y_prev}, ups, [1])
    y[30:30 + NEW_FACE, 1] = -0.02
    assert _new_direction(up, {"y": y, "y_prev": y_prev}, ups, [1])
    both = SimpleNamespace(contact_dv=np.r_[np.full((30, 1), 0.02), np.full((5, 1), -0.02)])
    assert not _new_direction(both, {"y": y, "y_prev": y_prev}, ups, [1])  # already known both ways


def test_the_far_face_is_past_the_gap_in_the_free_observations():
    """A box 0.3 deep along x (hand centres touching its faces at x = 1.0 and 1.3): the
    hand-alone observations behind the seen face are the hand resting against it (within
    millimetres) and the hand past the far face.  The unseen face is placed past the gap."""
    from planshift.learning.explore import Explorer

    rng = np.random.default_rng(0)
    seen = np.c_[np.full(12, 1.0) + rng.normal(0, 0.002, 12), rng.uniform(-0.05, 0.05, 12)]
    resting = np.c_[1.0 + rng.uniform(0, 0.006, 20), rng.uniform(-0.05, 0.05, 20)]
    free_behind = np.c_[1.3 + rng.uniform(0, 0.3, 200), rng.uniform(-0.2, 0.2, 200)]
    free_before = np.c_[1.0 - rng.uniform(0.01, 0.5, 300), rng.uniform(-0.2, 0.2, 300)]
    hand = np.r_[resting, free_behind, free_before]
    low = np.c_[hand, np.full(len(hand), 2.0)]  # columns: hand x, hand y, the box (at 2.0 throughout)
    gmap = SimpleNamespace(follow_=np.array([[1.0], [0.0]]))
    model = SimpleNamespace(map_between=lambda p, q: gmap,
                            discovery=SimpleNamespace(mode_data=lambda mode: {"y": low}))
    b = SimpleNamespace(pusher=0, pushed=1, pusher_cols=[0, 1], pushed_cols=[2], lower=0,
                        contact_dv=np.full((12, 1), 0.02))
    ex = Explorer.__new__(Explorer)
    ex.model = model
    p, sign, poly, depth = ex._far_face(b, np.array([0.0, 0.0, 2.0]), seen, seen[0], 1.0)
    assert sign == -1.0
    assert 0.29 < depth < 0.32, depth
    assert 1.29 < p[0] < 1.32
    assert poly[:, 0].min() < 1.01 and poly[:, 0].max() > 1.29  # the route goes round the whole box
