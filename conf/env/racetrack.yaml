simulation_frequency: 15
policy_frequency: 5
route_length_m: 500.0
checkpoint_every_m: 100.0
route_lane: 0
start_longitudinal_m: 5.0
initial_speed_kmh: 22.0
min_speed_kmh: 15.0
target_speed_kmh: 25.0
max_speed_kmh: 35.0
max_lane_offset_m: 3.0
max_heading_error_deg: 20.0
speed_grace_steps: 10
max_steps: 1500
failure_penalty: -10.0
other_vehicles: 3
traffic_min_speed_kmh: 18.0
traffic_max_speed_kmh: 30.0
spawn_clearance_m: 25.0
restart_from_checkpoint: true
# racetrack | generated:SEED | path/to/description.yaml (edgedrive.sim.track_geometry.from_mapping)
track: racetrack
# training mode draws each fresh episode's road and traffic from this set (empty: track, other_vehicles)
train_set: {tracks: [racetrack], generated: 16, generated_seed: 1000, other_vehicles_min: 1, other_vehicles_max: 6}
image: {width: 160, height: 80, pixels_per_m: 2.0, ego_column: 48}
# the ranges of generated tracks (generated:SEED here, and the training and held-out sets of `tracks`)
generator:
  curves_min: 4
  curves_max: 8
  right_curves_max: 2
  curve_min_deg: 30.0
  curve_max_deg: 180.0
  radius_min_m: 15.0
  radius_max_m: 40.0
  straight_min_m: 10.0
  straight_max_m: 60.0
  lane_width_m: 5.0
  lanes: 2
