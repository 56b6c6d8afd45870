# Beyond the paper: sixteen UAVs, eight obstacles. The arena grows with the line abreast
# (16 x 25 m wide) so that the formation starts inside it; the horizon and the meeting
# times keep 3U2O's proportions to the length of the flight (64 steps straight).
name: 16u8o
n_uavs: 16
n_obstacles: 8
arena_width: 800.0
arena_length: 800.0
formation_spacing: 25.0
max_steps: 160
meet_time: [16.0, 44.0]
