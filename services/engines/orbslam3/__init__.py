"""The ORB-SLAM3 engine: DBoW2 vocabulary training, settings files, an offline runner and the live engine.

``vocabulary`` and ``settings`` need only numpy/OpenCV; ``offline`` and ``engine`` (the live engine
behind ``arcoord.engines.runtime``) import the GPL-3 ``pyorbslam3`` bindings when they run, so only
the ORB-SLAM3 image has to install them.
"""
