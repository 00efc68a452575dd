"""ROS-free science layer: models, signals, estimators and reference simulations."""
