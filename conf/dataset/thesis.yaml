# The thesis's 10 evaluation episodes with the fp32 model, sampled with σ = 0.2, in each evaluation set.
episodes: 10
sigma: 0.2
seed: 1234
# Each set: `episodes` episodes on its tracks in turn, with other_vehicles drawn in [min, max].
sets:
  loop: {tracks: [racetrack], generated: 0, generated_seed: 0, other_vehicles_min: 3, other_vehicles_max: 3}
  # generated tracks whose seeds the training set never uses: roads the agent never saw
  heldout: {tracks: [], generated: 10, generated_seed: 900000, other_vehicles_min: 3, other_vehicles_max: 3}
  dense: {tracks: [racetrack], generated: 0, generated_seed: 0, other_vehicles_min: 6, other_vehicles_max: 6}
