"""Live estimates a ROS 2 node reads through rmw_zenoh: the key expressions, CDR payloads, attachment and
liveliness tokens of rmw_zenoh's design (ROS 2 Jazzy and later), on the worker's own Zenoh session.

- data key: `<domain>/<topic without its leading />/<DDS type name>/<type hash>`, for example
  `0/unloc/pose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/RIHS01_<64 hex>`;
- payload: the message in CDR (little-endian encapsulation), serialized by rosbags;
- attachment: the sequence number (int64), the source timestamp (int64 ns) and the publisher's 16-byte
  gid, in Zenoh's own serialization (zenoh.ext.z_serialize): 8 + 8 + 1 + 16 bytes;
- liveliness tokens, so that `ros2 topic list` and `ros2 topic echo` discover the publisher:
  `@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>` for the node and
  `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/MP/<enclave>/<namespace>/<node>/<topic>/<type>/<hash>/<qos>`
  for the publisher, with `/` in names written as `%` and an empty name as `%`.
"""

from __future__ import annotations

import hashlib
import threading
from functools import cache
from typing import Any

from unloc_stream.errors import ConfigError

POSE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
DEFAULT_POSE_TOPIC = "/unloc/pose"
ADMIN_SPACE = "@ros2_lv"
QOS_RELIABLE_VOLATILE_KEEP_LAST_10 = "1:2:1,10:0,0:0,0:1,0,0"
"""reliability:durability:history,depth:deadline s,ns:lifespan s,ns:liveliness,lease s,ns (rmw enum values:
reliable 1, volatile 2, keep-last 1, automatic 1; a zero duration is rmw's "unspecified")."""
MAX_DOMAIN = 232
"""The largest ROS domain id (as in DDS, 0..232)."""


@cache
def typestore() -> Any:
    """The rosbags type store of the ROS 2 distribution whose type hashes the keys carry."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def dds_type_name(msgtype: str) -> str:
    """`geometry_msgs/msg/Pose` -> `geometry_msgs::msg::dds_::Pose_` (the type name in keys and tokens)."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def mangle(name: str) -> str:
    """A ROS name in a liveliness token: each `/` written as `%`; an empty name is `%`."""
    return name.replace("/", "%") if name else "%"


def data_key(domain: int, topic: str, msgtype: str) -> str:
    """The key expression of a topic's samples."""
    return f"{domain}/{topic.strip('/')}/{dds_type_name(msgtype)}/{typestore().hash_rihs01(msgtype)}"


def node_token(domain: int, zid: str, node_id: int, node: str, namespace: str = "", enclave: str = "") -> str:
    """The liveliness token of a node."""
    return f"{ADMIN_SPACE}/{domain}/{zid}/{node_id}/{node_id}/NN/{mangle(enclave)}/{mangle(namespace)}/{node}"


def publisher_token(
    domain: int,
    zid: str,
    node_id: int,
    entity_id: int,
    node: str,
    topic: str,
    msgtype: str,
    qos: str = QOS_RELIABLE_VOLATILE_KEEP_LAST_10,
    namespace: str = "",
    enclave: str = "",
) -> str:
    """The liveliness token of a publisher."""
    return (
        f"{ADMIN_SPACE}/{domain}/{zid}/{node_id}/{entity_id}/MP/{mangle(enclave)}/{mangle(namespace)}/"
        f"{node}/{mangle(topic)}/{dds_type_name(msgtype)}/{typestore().hash_rihs01(msgtype)}/{qos}"
    )


def attachment(sequence: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's attachment: sequence number, source timestamp, 16-byte gid (Zenoh serialization)."""
    from zenoh.ext import Int64, z_serialize

    if len(gid) != 16:
        raise ValueError(f"a gid has 16 bytes, not {len(gid)}")
    return z_serialize((Int64(sequence), Int64(source_timestamp_ns), gid)).to_bytes()


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, gid) of an rmw_zenoh attachment; ValueError if it is none."""
    from zenoh import ZBytes
    from zenoh.ext import Int64, z_deserialize

    try:
        seq, ts, gid = z_deserialize(tuple[Int64, Int64, bytes], ZBytes(data))
    except Exception as exc:
        raise ValueError(f"not an rmw_zenoh attachment ({type(exc).__name__})") from None
    if len(gid) != 16:
        raise ValueError(f"an rmw_zenoh attachment's gid has 16 bytes, not {len(gid)}")
    return int(seq), int(ts), bytes(gid)


def check_domain(domain: int) -> int:
    """A ROS domain id; ValueError outside 0..MAX_DOMAIN."""
    if not 0 <= int(domain) <= MAX_DOMAIN:
        raise ValueError(f"a ROS domain id is 0..{MAX_DOMAIN}, not {domain}")
    return int(domain)


def resolve_domain(ros2: bool, domain: int | None) -> int | None:
    """The ROS domain of --ros2: `domain`, else $ROS_DOMAIN_ID, else 0; None without `ros2`. ConfigError
    for a domain without --ros2, or one that is no number in 0..MAX_DOMAIN."""
    import os

    if not ros2:
        if domain is not None:
            raise ConfigError("--domain: only with --ros2")
        return None
    text = str(domain) if domain is not None else os.environ.get("ROS_DOMAIN_ID", "0")
    where = "--domain" if domain is not None else "ROS_DOMAIN_ID"
    try:
        value = int(text)
    except ValueError:
        raise ConfigError(f"{where} {text!r}: not a number") from None
    if not 0 <= value <= MAX_DOMAIN:
        raise ConfigError(f"{where} {text!r}: a ROS domain id is 0..{MAX_DOMAIN}")
    return value


def check_topic_name(option: str, topic: str) -> str:
    """A ROS topic name (`/a/b`: tokens of letters, digits and `_`, none starting with a digit), as
    rmw_zenoh puts it into key expressions; ConfigError naming `option` otherwise."""
    import re

    if not isinstance(topic, str) or not re.fullmatch(r"/?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*",
                                                      topic):
        raise ConfigError(f"{option} {topic!r}: not a ROS topic name (/name/name, letters, digits and _)")
    return topic


def ros_node_name(name: str) -> str:
    """A valid ROS node name from a worker name: letters, digits and `_`, not starting with a digit."""
    import re

    out = re.sub(r"[^A-Za-z0-9_]", "_", name) or "unloc"
    return f"unloc_{out}" if not out.startswith("unloc") else out


def qos_text(transient_local: bool = False, depth: int = 10) -> str:
    """A publisher's QoS in its liveliness token: reliable, keep-last `depth`, volatile or transient-local."""
    return f"1:{1 if transient_local else 2}:1,{depth}:0,0:0,0:1,0,0"


class Ros2Node:
    """One ROS 2 node on a Zenoh session: its liveliness token, and the publishers it declares."""

    NODE_ID = 0

    def __init__(self, session: Any, domain: int, node: str) -> None:
        self.session = session
        self.domain = check_domain(domain)
        self.node = ros_node_name(node)
        self.zid = str(session.zid())
        self.token = node_token(self.domain, self.zid, self.NODE_ID, self.node)
        self._declared = session.liveliness().declare_token(self.token)
        self._next_entity = self.NODE_ID + 1
        self.publishers: list[Ros2Publisher] = []

    def publisher(
        self, topic: str, msgtype: str, transient_local: bool = False, depth: int = 10
    ) -> Ros2Publisher:
        """A publisher of `msgtype` on `topic`; a transient-local one keeps its last `depth` messages for
        subscribers that join later."""
        pub = Ros2Publisher(self, self._next_entity, topic, msgtype, transient_local, depth)
        self._next_entity += 1
        self.publishers.append(pub)
        return pub

    def close(self) -> None:
        """Withdraw every publisher and the node's token."""
        for pub in self.publishers:
            pub.close()
        self.publishers.clear()
        self._declared.undeclare()


class Ros2Publisher:
    """One rmw_zenoh publisher: its data key, gid, sequence numbers and liveliness token."""

    def __init__(
        self, node: Ros2Node, entity_id: int, topic: str, msgtype: str, transient_local: bool, depth: int
    ) -> None:
        import zenoh

        self.topic, self.msgtype = "/" + topic.strip("/"), msgtype
        self.key = data_key(node.domain, self.topic, msgtype)
        self.gid = hashlib.sha256(f"{node.zid}/{node.NODE_ID}/{entity_id}".encode()).digest()[:16]
        self.token = publisher_token(
            node.domain,
            node.zid,
            node.NODE_ID,
            entity_id,
            node.node,
            self.topic,
            msgtype,
            qos_text(transient_local, depth),
        )
        options = {
            "encoding": zenoh.Encoding("application/cdr"),
            "congestion_control": zenoh.CongestionControl.BLOCK,
        }
        if transient_local:
            import zenoh.ext

            self._publisher = zenoh.ext.declare_advanced_publisher(
                node.session,
                self.key,
                cache=zenoh.ext.CacheConfig(depth),
                publisher_detection=True,
                sample_miss_detection=zenoh.ext.MissDetectionConfig(),  # sequenced: no timestamping needed
                **options,
            )
        else:
            self._publisher = node.session.declare_publisher(self.key, **options)
        self._lock = threading.Lock()
        self._sequence = 0
        self._declared = node.session.liveliness().declare_token(self.token)

    def put(self, message: Any, source_timestamp_ns: int) -> None:
        """Publish one ROS 2 message (a rosbags typestore object) in CDR with rmw_zenoh's attachment."""
        payload = bytes(typestore().serialize_cdr(message, self.msgtype))
        with self._lock:
            self._sequence += 1
            self._publisher.put(
                payload, attachment=attachment(self._sequence, int(source_timestamp_ns), self.gid)
            )

    def close(self) -> None:
        """Withdraw the token and the publisher."""
        self._declared.undeclare()
        self._publisher.undeclare()


class Ros2PosePublisher:
    """Publishes each estimate as geometry_msgs/msg/PoseWithCovarianceStamped on `topic`, as a node
    `node` of ROS domain `domain`; `close()` withdraws it. The covariance is unknown and left zero."""

    def __init__(self, session: Any, domain: int, node: str, topic: str = DEFAULT_POSE_TOPIC) -> None:
        self._node = Ros2Node(session, domain, node)
        self._pub = self._node.publisher(topic, POSE_TYPE)
        self.key, self.tokens = self._pub.key, [self._node.token, self._pub.token]

    def message(self, stamp_ns: int, frame_id: str, position: Any, orientation_xyzw: Any) -> Any:
        """The ROS 2 message of one estimate."""
        import numpy as np

        t = typestore().types
        xyzw = dict(zip("xyzw", (float(v) for v in orientation_xyzw), strict=True))
        pose = t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](
                x=float(position[0]), y=float(position[1]), z=float(position[2])
            ),
            orientation=t["geometry_msgs/msg/Quaternion"](**xyzw),
        )
        header = t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](
                sec=int(stamp_ns) // 1_000_000_000, nanosec=int(stamp_ns) % 1_000_000_000
            ),
            frame_id=frame_id,
        )
        return t[POSE_TYPE](
            header=header, pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
        )

    def put_pose(self, stamp_ns: int, frame_id: str, position: Any, orientation_xyzw: Any) -> None:
        """Publish one estimate (the source timestamp is the estimate's time, as its header's stamp)."""
        self._pub.put(self.message(stamp_ns, frame_id, position, orientation_xyzw), int(stamp_ns))

    def close(self) -> None:
        """Withdraw the node, its publisher and their tokens."""
        self._node.close()


class Ros2TopicBridge:
    """The replay's topics for ROS 2 nodes: each message that has a ROS 2 type (as `unloc export ros2`
    gives it) is also published on its rmw_zenoh key; /tf_static transient-local."""

    def __init__(
        self, session: Any, domain: int, table: dict[str, Any], chosen: list[str], node: str = "unloc_replay",
        base_frame: str = "base_link",
    ) -> None:
        from unloc_stream.mcap.ros2_types import TF_STATIC, Ros2Converter, plan_topics, ros2_topic

        plan, self.left_out = plan_topics({t: table[t] for t in chosen})
        self._node = Ros2Node(session, domain, node)
        self._conv = Ros2Converter(typestore(), base_frame)
        self._infos = table
        self._plan = plan
        self._pubs = {
            t: self._node.publisher(
                ros2_topic(t),
                msgtype,
                transient_local=t == TF_STATIC,
                depth=max(1, min(1024, table[t].count or 1)) if t == TF_STATIC else 10,
            )
            for t, msgtype in plan.items()
        }

    def put(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Convert and publish one message of the file (topics without a ROS 2 type are left out)."""
        pub = self._pubs.get(topic)
        if pub is None:
            return
        info = self._infos[topic]
        where = f"{topic} at log time {log_time_ns}"
        pub.put(
            self._conv.convert(info.schema_name, info.message_encoding, self._plan[topic], data, where),
            log_time_ns,
        )

    def close(self) -> None:
        """Withdraw the node and its publishers."""
        self._node.close()
