"""uno.viz: the pictures (matplotlib, Agg): BEV sweeps and pseudo-labels (``bev``), BEV semantic occupancy
(``bev_semantic``), occupancy and point cloud forecasts (``forecast``, ``pointcloud``), figure writing
(``figures``)."""
