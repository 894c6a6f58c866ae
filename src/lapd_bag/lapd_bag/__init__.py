"""rosbag2 recording, playback, export and run reports for the lapd graph."""
