# map_building: GNSS-anchored scan-to-map registration on a voxel map (docs/MAPPING.md).
# Topics: points/georeferenced + odometry/georeferenced (+ save_map) -> map (transient
# local), map/path, odometry/mapped, map/planes (planes.enabled), /diagnostics.
map_building:
  ros__parameters:
    map_frame: map
    base_frame: base_link
    input_mode: georeferenced        # georeferenced | sensor (raw scans: LiDAR odometry)
    # CRS of the map frame for map.las: same names as the georeference node (share via /**)
    map_projection: enu              # enu | utm
    datum_lat_deg: .nan              # NaN: unknown (LAS written as local ENU at 0,0,0)
    datum_lon_deg: .nan
    datum_h_m: .nan
    utm_epsg: 0                      # 0: the WGS84 UTM zone of the datum
    output_dir: ''                   # products on shutdown / empty save_map request
    map_publish_period_s: 5.0        # `map` throttle (0: never)
    map_publish_points_per_voxel: 1
    planes_publish_period_s: 1.0     # map/planes at most this often, on change (0: every update)
    planes_worker: false             # planar-map EM in a worker process (same planes; process: on with 2+ CPUs)
    odometry_buffer_s: 10.0
    max_wait_s: 1.0                  # bag time a cloud may wait for odometry
    voxel_map:
      voxel_size_m: 0.25
      max_points_per_voxel: 8        # memory bounded by mapped area
      drop_dynamic: true
    registration:
      method: point_to_plane         # point_to_plane | gicp (open3d)
      source_voxel_m: 0.6
      max_correspondence_m: 1.0
      max_iterations: 20
      relative_rmse: 1.0e-05
      max_source_points: 1500
      kernel: tukey                  # tukey | huber | cauchy | gm | l2
      kernel_scale_m: 0.3
      normals_knn: 12
      degeneracy_threshold: 0.03     # min eigenvalue of H_tt / n
      degeneracy_min_lever_m: 0.3    # min RMS lever arm of a rotation
      min_inliers: 50
      coarse_voxel_m: 0.8            # FPFH + RANSAC (no pose prior)
      fpfh_radius_m: 4.0
      ransac_distance_m: 1.2
      ransac_iterations: 200000
      ransac_confidence: 0.999
      ground_cell_m: 1.0             # z-variance ground removal before FPFH
      ground_zvar_m2: 0.01
    planes:
      enabled: false                 # online EM planar map (issue 8): map/planes, planes.json
      keyframe_distance_m: 2.0       # EM update when the vehicle moved this far (keyframes)
      keyframe_max_skip: 3           # ... or after 3 skipped keyframes (slow platforms)
    min_range_m: 2.0
    max_range_m: 80.0
    local_map_radius_m: 40.0         # ICP target around the vehicle
    target_voxel_m: 0.6
    target_update_distance_m: 10.0
    target_update_scans: 20
    min_fitness: 0.3                 # below: ICP rejected, pose predicted (coarse retried)
    icp_sigma_floor_m: 0.02
    prior_step_sigma_m: 0.3          # per-scan uncertainty of the georeferenced prediction
    prior_step_sigma_deg: 0.5
    cv_step_sigma_m: 1.0             # ... of a constant-velocity prediction
    drift_per_metre: 0.005           # random-walk drift of scan-to-map registration
    drift_deg_per_metre: 0.005
    gnss_correlation_time_s: 30.0    # one independent GNSS fix per this many seconds ...
    gnss_correlation_sigma_m: 0.5    # ... at this GNSS sigma and above; scales with sigma below
    gnss_lost_sigma_m: 3.0           # prior sigma above this: GNSS lost -> LiDAR odometry
    max_correction_sigma: 4.0        # 6-DoF correction gate (GNSS/INS + drift covariance)
    reanchor_step_m: 0.05            # max GNSS pull per scan (re-anchoring without tearing)
    reanchor_step_deg: 0.05
    outage_prior: constant_velocity  # constant_velocity | georeferenced (INS) in outages
    icp_init: constant_velocity      # ICP start with GNSS: LiDAR constant velocity | prior
    deskew: true                     # sensor-frame input with point times
    start_attitude_sigma_deg: 0.3    # the map starts once the prior's attitude sigma is below
    start_max_wait_s: 5.0            # ... or this long after the first prior (INS alignment)
    coarse_enabled: true
    coarse_every_scans: 10
    quality_every_scans: 5           # q_a / q_r (registration quality indexes) cadence
    keyframe_distance_m: 1.0
    max_path_poses: 100000
