"""numpy's BLAS held to one thread while the pipeline's stages run.

The stages' matrix products are small, and numpy's idle OpenBLAS threads busy-wait between them: on 2 cores
that took CPU from OpenCV's KLT workers, the decoding thread and, in Blender, the UI. Tracking a 60-frame clip
cost 1.1-1.4 s of system time that way (0.3-0.4 s held), and tracking plus the gallery stage on two clips
9-10 s (0.8 s held), for the same wall time.
"""
from __future__ import annotations

from threadpoolctl import threadpool_limits

#: Decorator (or context manager) for a stage: one BLAS thread inside it, the caller's setting restored after.
one_blas_thread = threadpool_limits.wrap(limits=1, user_api="blas")
