"""The boundary SVM of paper III-C (III.7–III.12): estimator, dual QP, kernel, working set, selection.

:class:`BoundarySVM` is the estimator; the modules beside it are its parts.
"""
from planshift.boundary.svm.estimator import BoundarySVM

__all__ = ["BoundarySVM"]
