"""Motion mappings between groups (paper III-A, III-D, III.11) and mode keeping (Algorithm I).

* :mod:`~planshift.mapping.mappings` — θ → hand kinematics and group → group push maps, learned;
* :mod:`~planshift.mapping.adapters` — the two calls the chain motion makes of them;
* :mod:`~planshift.mapping.chain` — a tip-group displacement down the chain to Δθ (III.11);
* :mod:`~planshift.mapping.keeping` — Algorithm I with the corrected sign (DESIGN point 6).
"""
