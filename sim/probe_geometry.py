"""The tool on the UR3's flange: the F/T sensor and the convex probe, as dimensions.

Apart from `sim.ur3` (which builds the links in pybullet) so that the contact model and the
phantom can use the probe face without loading the physics engine.
"""

FT_SENSOR_LENGTH_M = 0.03  # ATI Mini40-like sensor between flange and probe
FT_SENSOR_RADIUS_M = 0.02
PROBE_LENGTH_M = 0.12  # sensor face to probe face
PROBE_FACE_RADIUS_M = 0.05  # curvature of the convex face (about probe y)
PROBE_FACE_WIDTH_M = 0.06  # aperture along probe x
PROBE_FACE_ELEVATION_M = 0.014  # footprint along probe y
