"""EgoPressure: pressure baked on the MANO UV chart, sampled at MANO vertices (kPa), eight Azure Kinect views."""
from converters.source import Source

SOURCE = Source(name="egopressure", converter="EgoPressureConverter", labels="pressure", reads_estimates=False,
                ground_truth_mano=True)
