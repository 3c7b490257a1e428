"""Structure-from-motion for one photo set: pycolmap steps, metric scale, outputs.

``reconstruct`` (the ``sfm`` stage's work for one set) runs, with progress and
cooperative cancel between batches: SIFT extraction, matching (exhaustive for small
sets, sequential beyond), incremental mapping, undistortion; then metric scale from
ArUco markers (``scale.py``) and the stage's files (``outputs.py``).
"""
