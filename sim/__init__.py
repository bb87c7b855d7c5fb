"""The simulated lab: UR3 arm, F/T sensor, probe, abdominal phantom, ultrasound, RGB-D camera.

`sim` is the only package that imports pybullet. It never imports `learner` or `server`.
"""
