"""Convert ContactPose (contactpose_data/full<P>_<intent>/<object>/ grasps) to a contact-only HOPE store."""
from converters.source import Source

SOURCE = Source(name="contactpose", converter="ContactPoseConverter", labels="contact", reads_estimates=False,
                ground_truth_mano=True)
