# The reference study's four shapes (sphere, torus, bullet, hourglass) on a table.
#
# Format: protocol/scene.py. Geometry is in model units (1 model unit = 25 mm with
# the study's mapping below), materials are SI. Each shape is scaled by 0.5 so all
# four fit into the Falcon's workspace (diameter 100 mm = 4 model units) together.
#
# The remote site (mmt serve remote-site) also reads perception: and dynamics:
# (protocol/site_scene.py): what it believes is off by a few millimetres and 20-30 %
# in stiffness - enough to feel - until its robot's contacts correct it; objects are
# discovered one by one; the bullet and the hourglass are free and slide when pushed.
# The operator's local mode (mmt operator --scene) ignores both blocks.
version: 1
name: demo
workspace:
  device_diameter_m: 0.1     # device workspace sphere: 100 mm ...
  world_diameter: 1.0        # ... maps onto 1 world unit ...
  object_scale: 0.25         # ... and models come in at 0.25: 1 model unit = 25 mm
  center: [0.0, 0.0, 0.5]    # model point at the centre of the device workspace
tool:
  radius_m: 0.001            # proxy sphere, 1 mm
objects:
  - name: table
    surface: table.json      # degree-1 NURBS square [-1, 1]^2 at z = 0, normal +z
    scale: 2.5               # 5 x 5 model units = 125 mm square
    eps: 0.01
    material: {stiffness: 600, damping: 0.5, static_friction: 0.4, dynamic_friction: 0.3,
               force_shading: false}
    perception: {position_error_mm: [0, 0, 2], stiffness_error_pct: -20}
  - name: sphere
    shape: sphere            # unit sphere -> radius 12.5 mm
    pose: {position: [0.9, -0.9, 0.5]}
    scale: 0.5
    eps: 0.005               # 0.005 * 0.5 * 25 mm = 0.0625 mm
    material: {stiffness: 800, damping: 0.5, static_friction: 0.2, dynamic_friction: 0.15}
    perception: {position_error_mm: 4, stiffness_error_pct: 25, control_point_noise_mm: 0.1}
  - name: torus
    shape: torus             # lies flat: tube radius 0.25, outer radius 0.75
    pose: {position: [-0.9, -0.9, 0.25]}
    scale: 0.5
    eps: 0.005
    material: {stiffness: 800, damping: 0.5, static_friction: 0.2, dynamic_friction: 0.15}
    perception: {position_error_mm: [3, 0, -2], rotation_error_deg: 2, stiffness_error_pct: -25,
                 discovery_s: 2}
  - name: bullet
    shape: bullet            # base disk on the table, nose up
    pose: {position: [-0.9, 0.9, 0.0]}
    scale: 0.5
    eps: 0.005
    material: {stiffness: 800, damping: 0.5, static_friction: 0.2, dynamic_friction: 0.15}
    perception: {position_error_mm: 3, stiffness_error_pct: 30, discovery_s: 4}
    dynamics: {kind: free, mass_kg: 0.15, ground_friction: 0.3}
  - name: hourglass
    shape: hourglass         # height 2 -> 1, stands on its lower cap
    pose: {position: [0.9, 0.9, 0.5]}
    scale: 0.5
    eps: 0.005
    material: {stiffness: 800, damping: 0.5, static_friction: 0.2, dynamic_friction: 0.15}
    perception: {position_error_mm: 3, scale_error_pct: 5, stiffness_error_pct: -20,
                 discovery_s: 6}
    dynamics: {kind: free, mass_kg: 0.3, ground_friction: 0.3}
