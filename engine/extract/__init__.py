"""From a trained field to what a modeler imports: surface, per-face labels, objects,
baked textures and the result package (the ``mesh``, ``texture`` and ``export`` stages).

    field_io   a saved field, rebuilt for queries (density, colour, semantics)
    surface    marching cubes inside the photographed region, clean-up, decimation
    labels     per-face element / damage labels from the semantic field, smoothed
    split      one object per label and connected instance, damage regions
    raster     triangle rasterisation in numpy (texel atlases, depth maps)
    bake       UV unwrap (xatlas) and colour from the photos
    gltf       glTF 2.0 binary files: write and read
    package    the result package: manifest, condition report, path checks
"""
