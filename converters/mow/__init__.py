"""Convert MOW (in-the-wild single images: images/, models/, poses.json) to a contact-only HOPE store."""
from converters.source import Source

SOURCE = Source(name="mow", converter="MOWConverter", labels="contact", reads_estimates=False, ground_truth_mano=True)
