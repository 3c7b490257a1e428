"""Dense multi-view stereo: per-photo depth, normal and confidence maps from
photo-consistency with the photo's best neighbours (``patchmatch``), the neighbours
themselves (``neighbours``), cross-view filtering (``consistency``) and the maps'
files and pictures (``maps``)."""
