"""On-sensor perception: candidates/heatmaps → person keypoints with covariances, feedback fusion."""
