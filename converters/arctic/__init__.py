"""Convert ARCTIC (raw_seqs MANO/object arrays, articulated templates, misc.json cameras) to a HOPE store."""
from converters.source import Source

SOURCE = Source(name="arctic", converter="ArcticConverter", labels="contact", reads_estimates=False, ground_truth_mano=True)
