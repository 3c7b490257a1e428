"""Sample heritage scenes with exact ground truth: the demo input, benchmark input and
training data. ``scenes`` builds them (in metres, from a seed), ``render`` renders a
photo set with cameras, per-face labelled mesh, label masks, depth and damage regions.
Rendering resets Blender's data, so it always runs in a Blender process of its own.
"""

# The command a Blender process runs to render a sample: loads this extension's folder
# as the package ``yingzao`` (so relative imports work outside Blender's extension
# system) and calls render.main with the arguments after "--".
LAUNCH_CODE = """
import importlib.util, sys
root = sys.argv[sys.argv.index("--") + 1]
spec = importlib.util.spec_from_file_location("yingzao", root + "/__init__.py", submodule_search_locations=[root])
package = importlib.util.module_from_spec(spec)
sys.modules["yingzao"] = package
spec.loader.exec_module(package)
from yingzao.addon.samples import render
sys.exit(render.main(sys.argv[sys.argv.index("--") + 2:]))
"""
