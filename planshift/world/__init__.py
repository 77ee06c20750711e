"""The world the agent lives in (paper II, IV): scenes, the DART simulator, babbling, ground truth.

* :mod:`~planshift.world.scene` — the scene format (arm, objects on rails, observation) and presets;
* :mod:`~planshift.world.simulator` — the quasi-static DART world (DESIGN point 1);
* :mod:`~planshift.world.babble` — motor babbling (III-A, IV step 1; DESIGN point 2);
* :mod:`~planshift.world.oracle` — the true geometry, which the learner never sees.
"""
