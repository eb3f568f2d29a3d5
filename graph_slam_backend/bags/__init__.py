"""rosbag2 tier (rosbags): bag I/O, offline replay on the session driver, live play, make_bag."""
