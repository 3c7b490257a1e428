"""Structure-from-motion for one photo set: pycolmap steps, metric scale, outputs.

The ``sfm`` stage (``engine/stages/sfm.py``, ``reconstruct_set``) runs these with
progress and cooperative cancel between batches: SIFT extraction, matching (exhaustive
for small sets, pairs chosen by retrieval beyond: ``retrieval.py``), incremental mapping, undistortion (``colmap.py``);
then metric scale from ArUco markers or a scale bar (``scale.py``), or the placement in a
survey's coordinates by control points (``control.py``), and the stage's files (``outputs.py``).
"""
