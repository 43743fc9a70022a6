"""Raw DDS round-trip limit: a Python rclpy ping-pong of a 24-float message between two
processes (reliable QoS), the ceiling any lock-step ROS path can reach on this machine.

    source env.sh && python bench/dds_pingpong.py --round-trips 3000
"""
import argparse
import os
import subprocess
import sys
import time

import numpy as np

PONG = r'''
import rclpy
from rclpy.node import Node
from std_msgs.msg import Float32MultiArray
from muscle_naf.ros_common import STREAM_QOS
rclpy.init()
node = Node('pong')
pub = node.create_publisher(Float32MultiArray, 'pong', STREAM_QOS)
stop = []
def echo(msg):
    if msg.data:
        pub.publish(msg)
    else:   # the empty message: the ping is done
        stop.append(True)
node.create_subscription(Float32MultiArray, 'ping', echo, STREAM_QOS)
while not stop:
    rclpy.spin_once(node, timeout_sec=0.5)
node.destroy_node()
rclpy.try_shutdown()
'''


def measure(round_trips: int) -> dict:
    import rclpy
    from rclpy.node import Node
    from std_msgs.msg import Float32MultiArray
    from muscle_naf.ros_common import STREAM_QOS
    pong = subprocess.Popen([sys.executable, '-c', PONG], env=dict(os.environ))
    rclpy.init()
    node = Node('ping')
    got = []
    pub = node.create_publisher(Float32MultiArray, 'ping', STREAM_QOS)
    node.create_subscription(Float32MultiArray, 'pong', got.append, STREAM_QOS)
    msg = Float32MultiArray(data=[0.5] * 24)
    deadline = time.monotonic() + 30
    while (pub.get_subscription_count() == 0 or len(got) == 0) and time.monotonic() < deadline:
        pub.publish(msg)
        rclpy.spin_once(node, timeout_sec=0.1)
    got.clear()
    lat = []
    t0 = time.perf_counter()
    for _ in range(round_trips):
        t = time.perf_counter()
        n = len(got)
        pub.publish(msg)
        while len(got) == n:
            rclpy.spin_once(node, timeout_sec=1.0)
        lat.append(time.perf_counter() - t)
    total = time.perf_counter() - t0
    pub.publish(Float32MultiArray())   # stops the pong
    try:
        pong.wait(timeout=10)
    except subprocess.TimeoutExpired:
        pong.kill()
        pong.wait()
    rclpy.try_shutdown()
    lat = np.array(lat) * 1000
    return {'round_trips_per_s': round_trips / total, 'median_ms': float(np.median(lat)),
            'p99_ms': float(np.percentile(lat, 99))}


if __name__ == '__main__':
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--round-trips', type=int, default=3000)
    a = ap.parse_args()
    from muscle_naf.isolation import claim_domain_id
    claim_domain_id()
    r = measure(a.round_trips)
    print(f"DDS ping-pong (24 float32, reliable): {r['round_trips_per_s']:.0f} round trips/s, "
          f"median {r['median_ms']:.2f} ms, p99 {r['p99_ms']:.2f} ms")
