"""OpenTouch (tactile glove + Aria RGB): per-vertex relative pressure on MANO from the 16x16 glove grid."""
from converters.source import Source

SOURCE = Source(name="opentouch", converter="OpenTouchConverter", labels="pressure", reads_estimates=True, ground_truth_mano=False)
