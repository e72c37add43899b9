"""Wire and file formats: CDR decoding of PolicyEvaluation, rosbag2 reading/writing, the recorder."""
