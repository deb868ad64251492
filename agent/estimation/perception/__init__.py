"""Perception: the evader's colour marker found in camera frames and ranged by the laser.

:mod:`.markers` is the image side (colour mask, blobs, shape, size and row scores),
:mod:`.laser_support` what the robot's own scan says about a candidate, and :mod:`.detector`
combines them into detection sets (:class:`~agent.types.DetectionSet`) and maps a detection
into the map frame.
"""
