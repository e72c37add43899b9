"""The pure core of the pipeline (numpy/torch, no ROS import), in data-flow order.

``policy`` (observation -> diagonal Gaussian) -> ``sampling`` (distributions from every policy joined into
samples on the same observation) -> ``diversity`` (window of samples -> distance matrix, SND, HSE).
"""
