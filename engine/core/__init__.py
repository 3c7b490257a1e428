"""The engine's light core: what the Blender add-on shares with the engine.

Standard library and numpy only (a layout test holds it), so Blender's Python, which
never has torch, scipy or OpenCV, imports it: the protocol between the two processes,
job and set names, the label taxonomy, the pinhole camera and frame geometry, the
operating-system layer, glTF and result-package reading and writing, the draft
primitives and the image metrics.
"""
