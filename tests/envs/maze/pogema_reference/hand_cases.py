"""Hand-made POGEMA parity cases (data only): read by record_traces.py."""

# Hand-made cases: digits are agent starts, 'g' is agent 0's goal. Each script line is one step's
# actions for agents 0..8 (missing trailing agents stay). 1 up, 2 down, 3 left, 4 right.
HAND_CASES = {
    "swap_corridor": (
        [
            "##########",
            "#.01....g#",
            "##########",
            "#.4235...#",
            "##########",
            "#.......6#",
            "#.7......#",
            "##########",
            "#8.......#",
            "##########",
        ],
        # 0<->1 swap; 2<->3 swap while 4 and 5 push into them: all stay. Then everyone trains left.
        ["434343", "333333344"],
    ),
    "train_agent0_back": (
        [
            "##########",
            "#012...#.#",
            "#......#.#",
            "#543...#.#",
            "#......#g#",
            "#678.....#",
            "##########",
            "..........",
            "..........",
            "..........",
        ],
        # trains to the right with the lowest index at the back (0-2) and at the front (3-5) until they
        # pile up against a wall; 6-8 push left into a wall
        ["444444333"] * 6,
    ),
    "train_agent0_front": (
        [
            "##########",
            "#.....012#",
            "#........#",
            "#.....543#",
            "#........#",
            "#....876.#",
            "#........#",
            "#.########",
            "#g.......#",
            "##########",
        ],
        # trains to the left into the border wall: agent 0 leads its train, 5 (the highest) leads the
        # other; 6-8 train right with the lowest index in front
        ["333333444"] * 7,
    ),
    "three_into_one": (
        [
            "##########",
            "#...0....#",
            "#..1.2...#",
            "#...7....#",
            "#..5.4...#",
            "#...3....#",
            "#..8.6...#",
            "#.......g#",
            "#........#",
            "##########",
        ],
        # (2,4) wanted by 0, 1, 2 and 7: 0 wins; (4,4) by 3, 4 and 5: 3 wins. Then three movers into a
        # stayer while 1 wins (2,4) as 0 leaves it; then a train 0-1-7-3 down and a 6-vs-8 conflict.
        ["243134010", "143034020", "223200324"],
    ),
    "rotation_2x2": (
        [
            "##########",
            "#03.....g#",
            "#12......#",
            "#........#",
            "#..58....#",
            "#..674...#",
            "#........#",
            "#........#",
            "#........#",
            "##########",
        ],
        # 0-3 rotate clockwise three times. 5-8 rotate clockwise while 4 asks for (5,4), a cell 8 wants:
        # 4 has the lower index, so 8 stays and the whole rotation with it; then 5-8 rotate alone.
        ["413234132", "241304132", "3241"],
    ),
    "into_stayer": (
        [
            "##########",
            "#.01.....#",
            "#........#",
            "#.23#....#",
            "#........#",
            "#.456....#",
            "#........#",
            "#.78.....#",
            "#g.......#",
            "##########",
        ],
        # 0 into stayer 1; 2 into 3, who bumps a wall; 4 -> 5 -> 6, where 6 stays; 7 into 8, who moves
        # off in the same step (a train)
        ["404444044", "4", "2"],
    ),
    "walls_borders": (
        [
            "0#.......1",
            "..#.......",
            "....#.....",
            "....2#....",
            "..........",
            "...#3#....",
            "....#.....",
            ".......#4.",
            "5......#g.",
            "6.......78",
        ],
        # corners, the map edge and interior walls in every direction, mixed with a few agent blocks
        ["114332224", "341423342", "422212214", "243143142", "3131"],
    ),
    "head_on_gap": (
        [
            "##########",
            "#0.1.....#",
            "#........#",
            "#3.2.....#",
            "#........#",
            "#.4.5.6..#",
            "#........#",
            "#.7.8....#",
            "#.......g#",
            "##########",
        ],
        # one free cell between two movers: 0 beats 1, 2 beats 3, 4 beats 5, 7 beats 8
        ["433443343"],
    ),
    "vertex_loser_follower": (
        [
            "##########",
            "#015.....#",
            "#...2....#",
            "#........#",
            "#.346....#",
            "#........#",
            "#.7.8....#",
            "#........#",
            "#.......g#",
            "##########",
        ],
        # 5 and 2 both want (1,4): 2 wins, so 5 stays and 1 and 0 behind it stay too, while the train
        # 3-4-6 moves. Then 2 leaves and 5, 1, 0 follow it.
        ["441444400", "444004"],
    ),
    "reach_goal": (
        [
            "##########",
            "#0.g.....#",
            "#1.......#",
            "#........#",
            "#.2345678#",
            "#........#",
            "#........#",
            "#........#",
            "#........#",
            "##########",
        ],
        # agent 0 reaches its goal on step 2 (the JAX env terminates there) and then walks on
        ["44", "442222222", "41111111", "4"],
    ),
}
