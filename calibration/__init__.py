"""Probe-to-robot (spatial) and scanner-to-robot (temporal) calibration.

`spatial`: the least-squares rigid transform `base` -> `probe` from matched points, with its
residuals, outlier rejection and the elevation-peak fit that puts points in the image plane.
`temporal`: the lag between the scanner's frame stamps and the robot's pose stamps.
`procedure`: the calibration run on any rig, through `hil.acquisition.Acquisition`.
"""
