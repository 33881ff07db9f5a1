"""Convert DexYCB (subject/sequence/camera-serial folders) to a HOPE store with distance-based contact."""
from converters.source import Source

SOURCE = Source(name="dexycb", converter="DexYCBConverter", labels="contact", reads_estimates=False, ground_truth_mano=True)
