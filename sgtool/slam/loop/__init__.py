"""Loop closure for long scans: keyframe database, place recognition, verification, pose graph
and map correction (issue 27).

Modules (each testable alone; none imports the pipeline):
- ``vocabulary``: a bag of binary words learnt online from the run's own ORB descriptors.
- ``database``: :class:`~sgtool.slam.loop.database.KeyframeDatabase` of what recognising and
  registering a keyframe needs (pose, downscaled cloud with normals and colours, ORB with depth).
- ``retrieval``: loop candidates by appearance (ignores poses) and by pose + co-visibility.
- ``verify``: ORB matches with depth -> 3D-3D RANSAC -> Open3D ICP -> accept / reject with reason.
"""
