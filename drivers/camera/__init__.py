"""Camera sources: OpenCV capture paired with trigger times; optional RealSense LiDAR."""
