"""Direct pushes beside the chain (ours; issue 12, DESIGN 13).

The paper's assumption II makes the groups a chain: group k pushes group k + 1, and the
mode in which k + 1 moves is {1, …, k + 1}.  The mode discovery gives each group the one
pusher its moves depend on (:mod:`planshift.modes.groups`).  Where the hand can also reach
a later object directly — one two along the rail, with room to touch it — the discovery
sees {hand, that object} with the groups between still: a set against the chain.  Under
noise the same set appears when a push through the chain went unseen in the object
between.  The two are told apart by what the group between did: pushing something on, it
moved as far as what it pushed; bypassed, it stayed where it was.

A set against the chain is a *direct link* q → h when

* without h it is a chain prefix — q's own chain (the hand, or the hand and the
  objects up to q) — and h's pusher p is not in it;
* it was seen in at least ``MIN_STEPS`` steps, and in those steps p stayed still: its
  median step is under ``STILL`` of h's.

The discovery can also attach h one link too low: under noise, or when the hand brushed h
first, h's pusher p comes before q on the chain, and the chain's own push q → h is then a
set that holds p.  Such a set {chain of q} ∪ {h} is a *through link* q → h when it was seen
in ``MIN_STEPS`` steps, q moved with h (its median step at least ``STILL`` of h's: it
pushed h on), and q's own mode was seen at least as often as h's — the mode a push q → h
starts from, where the reverse h → q would start from h's (seen 3 times against 154 in
family scene 25, whose every box and disc target was refused for want of the box's
boundary with the disc in the discovery's chain hand → box).

Every other set against the chain (an object moving while the hand was still, …) is
noise: the transition tracker skips it, and no boundary or mapping is fitted to it.  A
direct link gets its own motion mapping and boundary (:func:`planshift.learning.protocol._fit`),
and the planner may push h along that chain instead of the discovery's
(:meth:`planshift.learning.model.Model.chains`).
"""
from __future__ import annotations

import numpy as np

MIN_STEPS = 5
STILL = 0.5


def primary_chain(pushers: list, g: int) -> list[int]:
    """The discovery's chain from the hand (group 0) to ``g``."""
    out = [g]
    while pushers[out[-1]] is not None and pushers[out[-1]] >= 0:
        out.append(int(pushers[out[-1]]))
    return out[::-1]


def direct_links(discovery) -> list[tuple[int, int, int]]:
    """(q, h, mode) for every direct link q → h the discovered modes show (see the module docstring)."""
    pushers = discovery.pushers_
    groups = discovery.groups_
    out = []
    counts = discovery.mode_counts_
    for mode, gs in enumerate(discovery.mode_groups_):
        s = set(gs)
        for h in gs:
            p = pushers[h]
            if p is None:
                continue
            rest = s - {h}
            if not rest:
                continue
            q = max(rest, key=lambda g: (len(primary_chain(pushers, g)), g))
            if set(primary_chain(pushers, q)) != rest or (p in s and p == q):
                continue
            data = discovery.mode_data(mode)
            if len(data["y"]) < MIN_STEPS:
                continue
            step = data["y"] - data["y_prev"]
            dh = float(np.median(np.linalg.norm(step[:, groups[h]], axis=1)))
            if p not in s:  # a direct push: p, bypassed, stayed still
                if float(np.median(np.linalg.norm(step[:, groups[p]], axis=1))) < STILL * dh:
                    out.append((int(q), int(h), int(mode)))
                continue
            # a through link: q pushed h on, from q's own mode (seen at least as often as h's)
            own_q = discovery.mode_of_groups(primary_chain(pushers, q))
            own_h = discovery.mode_of_groups(primary_chain(pushers, h))
            n_q = counts[own_q] if own_q is not None else 0
            n_h = counts[own_h] if own_h is not None else 0
            if n_q >= MIN_STEPS and n_q >= n_h and \
                    float(np.median(np.linalg.norm(step[:, groups[q]], axis=1))) >= STILL * dh:
                out.append((int(q), int(h), int(mode)))
    return out
