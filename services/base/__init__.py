"""Mobile base: lidar, SLAM, navigation, target approach."""
