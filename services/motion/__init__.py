"""Motion control: IK, reachability, streamed jerk-limited motion, the grasp action."""
