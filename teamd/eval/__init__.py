"""Evaluation against the paper: the experiment matrix, MRPT's RBPF SLAM baseline, metrics,
figures and ``docs/RESULTS.md`` (``teamd eval``)."""
