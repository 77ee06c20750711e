"""Planning and control through modes (paper III-G, Algorithm II).

* :mod:`~planshift.planning.planner` — steps 1–3: target mode, τ†, g† and via points;
* :mod:`~planshift.planning.approach` — getting to a via point from the right side;
* :mod:`~planshift.planning.controller` — step 4, closed loop with re-planning, and rollouts.
"""
