# The paper's data pre-processing (mtpp.data.samples.ProcessConfig). Part of the cache key.
history_steps: 4          # past keyframes besides the current one (2 s at 2 Hz)
future_steps: 12          # predicted keyframes (6 s at 2 Hz), all must be annotated
frame: translation        # translation (paper: relative to the current position) | heading
smoothing: filter         # input positions: filter (causal constant-velocity Kalman filter, filterpy-checked)
                          # | none (raw annotations) | track (RTS over the whole track: the paper-literal
                          # reading, LEAKS THE FUTURE into the inputs; warns, metrics.json choice/leaks_future)
smoothing_kwargs: {}      # Kalman noise: process_noise (m/s², default 2.0), measurement_noise (m, default 0.1)
target: raw               # future to learn and score: raw (annotations, as benchmarks score) | smoothed (RTS)
max_angle_deg: 30.0       # deg, direction filter: lanes deviating more are removed
points_ahead: 17          # lane points after the nearest one (18 points, 85 m)
spacing: 5.0              # m between lane centre points
on_lane_distance: 2.0     # m, agents farther from every lane are dropped (parked cars)
on_lane: region           # "in the lane region": region (inside a lane / lane-connector polygon, or within
                          # on_lane_distance of a full-resolution centreline) | centreline (the earlier literal
                          # proxy: within on_lane_distance of the 5 m-resampled centrelines; see README)
moving_lane_distance: 3.5 # m, on_lane=region: tolerance to a centreline for an agent moving now (|X_t| >=
                          # min_direction_speed, judged from the past only); parked cars keep on_lane_distance
extension_backtrack: true # true: a next-lane candidate whose own continuation ends short of 85 m is discarded
                          # and the next candidate (then the lane graph's successors) is tried | false (paper)
unextendable_side: mask   # a side lane that cannot be extended is masked (mask) | drops the agent (drop, paper)
lane_radius: 20.0         # m, surrounding lanes have a centre point this close (paper: unstated)
extension: geometric      # geometric (paper, nearest point to the virtual point) | graph (lane successors)
max_join_distance: 10.0   # m, an extension candidate needs a centre point this close to the virtual point
max_join_angle_deg: 90.0  # deg, an extension candidate may turn the lane at most this much where it joins
                          # (no lane input folding back on itself); 180 = the paper's rule (no test)
min_side_offset: 1.5      # m, lanes closer than this to the middle lane's line (its own next/previous
                          # chunks) are not side lanes; 0 = the paper's literal rule (see docs)
raster_size: 64           # px per side of the drivable-area patch for model=map (0 = none)
raster_extent: 128.0      # m covered by one patch side (the 6 s reach at 50 km/h is ~83 m)
raster_resolution: 0.5    # m per cell of the scene grid the patches are sampled from
turn_threshold_deg: 30.0  # deg of heading change over the future that counts as a turn
min_direction_speed: 1.0  # m/s; a slower agent's direction X_t is its annotated heading (displacement is noise)
