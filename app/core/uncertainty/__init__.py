"""Localization uncertainty: single-point fixes (eq. 17), the map over the floor and the anchors' ellipsoids (eq. 18), downlink TDoA."""
