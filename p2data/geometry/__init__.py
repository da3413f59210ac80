"""Pure geometry on numpy arrays: cameras, rigid transforms, registration, voxel grids.

No files, no logging, no hidden randomness. Conventions (docs/conventions.md): points are
(N, 3) rows, pixel (u, v) = (column, row) with pixel centres at integers, ``T_a_b`` maps
coordinates in frame b to frame a, depth is float32 metres with 0 = invalid.
"""
