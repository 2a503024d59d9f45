"""Probe-to-robot (spatial) and scanner-to-robot (temporal) calibration: the algorithms, on any data.

`spatial`: the least-squares rigid transform `base` -> `probe` from matched points, with its
residuals, outlier rejection and the elevation-peak fit that puts points in the image plane.
`temporal`: the lag between the scanner's frame stamps and the robot's pose stamps.
`pattern`: where the calibration goes (search points, grid), the elevation search, the tip's
coherent amplitude, and the result. The run that moves a rig along the pattern is
`hil.calibration_procedure`; nothing here imports `hil`.
"""
