# obstacle_detection: road points, 2.5D elevation grid, objects, tracks (docs/OBSTACLES.md).
# Topics: points/fused (any vehicle-frame cloud; its `age` field gives the number of fused
# frames), odom (optional ego pose), /tf, /tf_static -> obstacles/markers, points/ground,
# points/obstacles, obstacles/grid, /diagnostics; finalize: obstacles.json.
obstacle_detection:
  ros__parameters:
    mode: forward                  # forward (x in [0, range_ahead]) | 360 (spinning sensors)
    cell_length_m: 0.6             # grid cell along x
    cell_width_m: 0.4              # grid cell along y
    range_ahead_m: 50.0
    range_behind_m: 50.0           # 360 mode only
    lateral_m: 10.0                # grid covers |y| <= lateral_m
    density_threshold: 4           # points per obstacle cell with density_reference_frames
    density_reference_frames: 6    # ... scaled linearly with the fused frame count
    min_density: 2                 # floor of the scaled threshold (one sparse frame)
    density_range_m: 25.0          # beyond: threshold * (density_range_m / r)^power (0: off)
    density_range_power: 2.0       # returns per cell fall ~1/r^2 (azimuth x elevation)
    max_height_m: 4.0              # obstacle cells stay below this (tall structure: no)
    tall_band_m: 1.5               # continuous points within this below max_height = tall
    max_width_m: 3.0               # size filter (oriented box)
    max_length_m: 12.0
    min_cells: 2
    gap_fill_cells: 1              # unobserved cells bridging one object's parts
    gap_fill_lateral: false        # ... also sideways (y); false: along x only
    gap_fill_weak: true            # ... also cells with non-ground points below the threshold
    gap_fill_shadow_deg: 0.5       # ... only in an obstacle's shadow (bearing bins, deg; 0: any)
    split_oversize: true           # a too-large bridged component: its own cells' parts
    split_length_m: 7.0            # ... also when longer than this (two parked cars)
    box_angle_steps: 18            # orientations tried for the minimum-area box (90 deg)
    recent_frames: 3               # > 0: cells dense in the newest N frames count too;
                                   # 0, 0, -1 for these three: the method as published
                                   # (moving objects smear over the fused window)
    min_newest_points: 1           # an object needs points of the newest frame (no ghosts)
    box_max_age: 0                 # >= 0: boxes from fused frames up to this age; -1: all
    box_min_points: 3
    ground_roi_margin_m: 2.0       # >= 0: classify ground only in the grid extent + this
    age_field: age
    ring_fields: [ring, layer]     # point field of the scan line (ground occluder test)
    reflectance_field: intensity
    reflectance_scale: 1.0         # reflectance = field / scale, in [0, 1]
    base_height_m: 0.55            # base_link above the road (the simulator's vehicle);
                                   # ground prior = this + z(cloud frame in base_link)
    fixed_frames: [map, odom]      # TF frames tried for tracking in a fixed frame
    ground:
      method: line_sweep           # line_sweep (polar histogram) | zvar (z-variance grid)
      sensor_height_m: 1.8         # prior height of the cloud frame above the road
      estimate_sensor_height: true # refine it from the own lane every cloud
      height_search_m: 0.6
      prefilter_height_m: 0.5      # points higher than this above the road line: no vote
      prefilter_slope_deg: 0.0     # the pre-filter grows by tan(this) per metre
      band_m: 0.2                  # band of a swept line (full width)
      ground_tolerance_m: 0.2      # ground: at most this above the fitted road
      pitch_min_deg: -10.0         # swept pitch angles
      pitch_max_deg: 10.0
      pitch_step_deg: 0.2
      sector_deg: 10.0             # the road line is fitted per azimuth sector ...
      band_edges_m: [0.0, 6.0, 12.0, 20.0, 30.0, 42.0, 60.0, 85.0, 120.0]  # ... and band
      min_support: 4               # points for a sector/band line to be trusted
      max_pitch_change_deg: 5.0    # road pitch change from one band to the next
      ring_spread_m: 1.0           # a line on one ring (inliers within this) may change
      ring_max_change_deg: 1.0     # ... the pitch by at most this
      level_start: true            # first band held near level (bumper scanners: car faces)
      level_ring_rise_m: 0.3       # ... a one-ring first line at most this off level
      compact_max_coverage: 0.0    # > 0 (0.3 for spinning sensors): a far line on a short
      compact_min_range_m: 30.0    # ... arc (a car's ring) is no road
      lowest_line_fraction: 0.25   # > 0: from lowest_line_min_range_m on, the road is the
      lowest_line_min_range_m: 30.0  # ... lowest line with this fraction of the best count
      neighbour_sectors: 2         # a sector with no road yet borrows +-N sectors' line
      sector_outlier_deg: 1.0      # a sector pitch this far from its neighbours' median
      fit_max_points: 12000        # fit on a subsample (thinning points nearer than ...)
      fit_dense_range_m: 20.0
      column_height_m: 0.05        # candidate with raised points above it in its cell: wall foot
      column_top_m: 2.0
      column_relative: true        # ... also from a candidate below the road line (one raised pt)
      step_height_m: 0.0           # > 0: candidates above their 3x3 cells' lowest point (off)
      step_cell_m: 0.25
      step_extent_m: 60.0
      occluder_height_m: 0.35      # > 0: a candidate its own ring shows this far above the
      occluder_min_range_m: 20.0   # ... road (the ring reaches the road farther beside it)
      occluder_max_range_m: 200.0  # ... tested between these ranges
      occluder_window_deg: 10.0    # ... farthest return of the ring within +-this azimuth
      occluder_gap_far: true       # ... azimuths without a return count as beyond range
      occluder_gap_window_deg: 5.0 # ... within +-this
      occluder_gap_range_m: 100.0  # ... taken as this range (about the sensor's range)
      face_min_m: 0.03             # > 0: a candidate nearer than face_max_range_m that its
      face_max_m: 0.12             # ... ring reaches the road this far below is on a curb
      face_max_range_m: 20.0       # ... face: not ground, not in the grid; 0: off
      face_window_deg: 3.0         # ... farthest return of the ring within +-this azimuth
      use_reflectance: false       # keep bright points (lane marks) in the histogram
      reflectance_threshold: 0.8
      zvar_cell_m: 0.5             # zvar method only
      zvar_max_std_m: 0.05
      zvar_max_step_m: 0.3
      zvar_neighbourhood_m: 4.0
    tracking:
      enabled: true
      measurement_noise_m: 0.3     # box centre noise
      accel_noise_mps2: 3.0        # constant-velocity model's white acceleration
      initial_velocity_std_mps: 8.0
      gate_chi2: 13.8              # squared Mahalanobis gate (2 dof)
      gate_distance_m: 4.0
      min_hits: 3                  # birth: confirmed after this many hits
      max_misses: 3                # death: after this many missed frames
      max_coast_s: 1.0
      max_dt_s: 2.0                # a larger time step (or a step back) resets
