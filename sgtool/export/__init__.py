"""Exports of a run: Gaussian PLY, MeshLab point clouds, TSDF meshes, COLMAP models.

One module per format (docs/export.md describes every file):
    ply       3DGS-layout Gaussian PLY with semantic embeddings and labels (lossless round trip)
    points    MeshLab-friendly coloured point cloud of the Gaussian centres with labels
    mesh      TSDF fusion (Open3D VoxelBlockGrid) of depth/colour rendered from the map,
              plus a semantic mesh whose vertices carry a label and the class colour
    colmap    camera, estimated poses and coloured points3D, written with pycolmap
    meshio    triangle-mesh PLY read/write (vertex colour, label) shared by mesh and compare
    common    atomic PLY writes, classes.json legends, class palettes

Heavy optional modules (open3d, pycolmap) are imported inside the functions that use them.
"""
