"""Browser views of haptic sessions (viser): :mod:`.scene_view` (generic server, meshes,
markers), :mod:`.session_view` (one session's picture), :mod:`.live` and :mod:`.replay`."""
