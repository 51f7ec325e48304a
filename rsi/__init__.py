"""The KUKA RSI protocol: the <Rob>/<Sen> codec both ways and the robot's Ethernet config (no sockets).

The gateway's side: rsi.rob_parser (RobParser, parse_rob) reads the robot's `<Rob>` into an
rsi.robot_frame.RobotFrame; rsi.sen_reply (SenBuilder) writes our `<Sen>` reply. The robot's
side, for the emulated controller and the benches only: rsi.robot_side (RobBuilder,
parse_sen). Shared: rsi.elements (names, bounds, channel types), rsi.errors (RsiRejected),
rsi.xml_scan (the XML subset and its checks), rsi.rob_layout (the SEND list's shape),
rsi.ethernet_config (the robot's RSI_EthernetConfig.xml).
"""
