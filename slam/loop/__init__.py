"""Loop closure: appearance retrieval over keyframes and metric relocalization."""
