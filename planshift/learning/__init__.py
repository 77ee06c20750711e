"""Learning (paper III-F, IV): the protocol, exploration, transition sequences and reach, the model.

* :mod:`~planshift.learning.protocol` — Section IV's steps 1–5 as one call, :func:`learn`;
* :mod:`~planshift.learning.explore` — exploration of a mode with mode keeping;
* :mod:`~planshift.learning.reach` — T (III.26), g_τ (III.27–III.28), D_τ(g) and R_τ(g) (III.29–III.30);
* :mod:`~planshift.learning.model` and :mod:`~planshift.learning.modelio` — the model and its file format.
"""
