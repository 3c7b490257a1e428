"""The INeRF-IPSA engine: photo sets in, labelled and textured heritage models out.

This package never imports bpy. Importing it must stay cheap: the add-on imports
``engine.core`` (standard library and numpy only) inside Blender, whose Python has no
numpy 2, torch, OpenCV or pycolmap. The rest is imported by the stages that need it.
"""

__version__ = "0.1.0"
