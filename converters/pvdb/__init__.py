"""PressureVisionDB: Sensel pad pressure lifted onto MANO vertices posed from a hand reconstructor."""
from converters.source import Source

SOURCE = Source(name="pvdb", converter="PVDBConverter", labels="pressure", reads_estimates=True, ground_truth_mano=False)
