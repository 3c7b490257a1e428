"""The INeRF field: a radiance field with a semantic head (paper Eq. 1-7).

``encoding`` (Eq. 1 and the multiresolution grid), ``model`` (the fast field and the
paper's vanilla NeRF), ``occupancy`` (empty-space skipping), ``render`` (rays,
samples, volume rendering Eq. 2-4), ``losses`` (Eq. 5-7 and the semantic loss),
``data`` (cameras and photos of one photo set in the unit box), ``train`` (the
training loop with checkpoints and evaluation). Imports torch.
"""
