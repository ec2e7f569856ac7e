"""uno.eval: the paper's evaluations: 4D occupancy (``occupancy``, ``recall``, ``visibility``), point cloud
forecasting (``forecast``, ``pointcloud_metrics``, ``baselines``, ``av2_challenge``), BEV semantic occupancy
(``bev_metrics``), the learned renderer (``ray_training``) and paired bootstraps (``bootstrap``)."""
