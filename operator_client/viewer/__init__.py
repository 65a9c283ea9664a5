"""Browser views of haptic scenes (viser): :mod:`.scene_view`."""
