"""Mode boundaries (paper III-C, III-E): the Gaussian-kernel SVM, its node curves, the learned boundary.

* :mod:`~planshift.boundary.svm` — the Lagrangian-SVM dual on OSQP, its working sets and (σ, ν) search;
* :mod:`~planshift.boundary.curve` — node curves z_ij(s) and points (III.13–III.20);
* :mod:`~planshift.boundary.nlp` — the CasADi/IPOPT problems that fit them (III.21–III.24);
* :mod:`~planshift.boundary.fit` — one bin's curves from the SVM and the data;
* :mod:`~planshift.boundary.learned` — a boundary's SVM with its curves per bin.
"""
