"""The INeRF-IPSA engine: photo sets in, labelled and textured heritage models out.

This package never imports bpy. Importing it (or its standard-library modules
``protocol`` and ``taxonomy``) must stay cheap: the add-on imports ``engine.protocol``
inside Blender, whose Python has no numpy 2, torch, OpenCV or pycolmap. Heavy modules
are imported by the stages that need them.
"""

__version__ = "0.1.0"
