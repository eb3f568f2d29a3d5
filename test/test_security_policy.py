"""The shipped SROS2 policy names exactly what the node creates, and the README says how to use it.

``security/graph_slam_backend.policy.xml`` (installed to ``share/graph_slam_backend/security``)
is read as ``ros2 security create_permission`` reads it: a name starting with ``/`` is
absolute, ``~/`` is under the node, anything else is relative to the profile's ``ns``
(sros2's ``permissions.xsl``).  Each enclave is compared, both ways, with the topics and
services of the real node started in this process with rclpy (the plain node for
``/graph_slam_backend``, the managed one configured and activated for
``/graph_slam_backend_managed``; ``use_sim_time`` on, so that ``/clock`` is subscribed), as
the node's own graph reports them (``get_publisher_names_and_types_by_node`` ...; this also
lists ``/rosout``, which rcl creates), checked against the node object's own lists.  The one
name a node here cannot create is ``/tf``: it needs ``tf2_ros``, which a ROS install has and
the PyPI wheels do not.

The wheels' Fast DDS is built without the DDS security plugins, so the policy is not
enforced here (the README says so); this checks what a real Jazzy would enforce.
"""

from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.parameter import Parameter  # noqa: E402
from rclpy.signals import SignalHandlerOptions  # noqa: E402

from graph_slam_backend.ros.managed_node import ManagedBackendNode  # noqa: E402
from graph_slam_backend.ros.node import BackendNode  # noqa: E402
from graph_slam_backend.ros.node_core import STATE_SERVICES  # noqa: E402

try:
    import tf2_ros
except ImportError:
    tf2_ros = None

REPO_ROOT = Path(__file__).resolve().parent.parent
POLICY = REPO_ROOT / "security" / "graph_slam_backend.policy.xml"
INSTALLED_POLICY = "share/graph_slam_backend/security/graph_slam_backend.policy.xml"
ENCLAVES = {"/graph_slam_backend": BackendNode, "/graph_slam_backend_managed": ManagedBackendNode}
#: (element, its qualifier attributes, the child element), after sros2's policy.xsd.
RULES = {"topics": (("publish", "subscribe"), "topic"),
         "services": (("reply", "request"), "service")}


def expand(name: str, ns: str, node: str) -> str:
    """The fully qualified name of a policy expression (sros2's permissions.xsl)."""
    prefix = ns if ns.endswith("/") else ns + "/"
    if name.startswith("/"):
        return name
    if name.startswith("~"):
        return prefix + node + name[1:]
    return prefix + name


def read_policy(path: Path = POLICY) -> dict[str, dict[str, set[str]]]:
    """``{enclave path: {publish|subscribe|reply|request: names}}``; checks the structure."""
    root = ET.parse(path).getroot()
    assert root.tag == "policy" and root.get("version") == "0.2.0"
    assert [child.tag for child in root] == ["enclaves"]
    out: dict[str, dict[str, set[str]]] = {}
    for enclave in root.find("enclaves"):
        assert enclave.tag == "enclave" and enclave.get("path", "").startswith("/")
        rules: dict[str, set[str]] = {q: set() for qs, _ in RULES.values() for q in qs}
        for profiles in enclave:
            assert profiles.tag == "profiles"
            for profile in profiles:
                assert profile.tag == "profile", profile.tag
                ns, node = profile.get("ns"), profile.get("node")
                assert ns and node, profile.attrib
                for group in profile:
                    qualifiers, child = RULES[group.tag]
                    used = [q for q in qualifiers if group.get(q) is not None]
                    assert used and all(group.get(q) == "ALLOW" for q in used), group.attrib
                    names = [e.text.strip() for e in group]
                    assert names and all(e.tag == child for e in group), group.tag
                    for q in used:
                        rules[q].update(expand(n, ns, node) for n in names)
        assert enclave.get("path") not in out
        out[enclave.get("path")] = rules
    return out


def _resolved(node, name: str, service: bool = False) -> str:
    """A name as the node created it (``~/stats``, ``odometry``), fully qualified."""
    return node.resolve_service_name(name) if service else node.resolve_topic_name(name)


def created_interface(node) -> dict[str, set[str]]:
    """What the running node created, from its own graph; the node's lists must agree."""
    name, ns = node.get_name(), node.get_namespace()

    def names(found) -> set[str]:
        return {topic for topic, _ in found}

    out = {
        "publish": names(node.get_publisher_names_and_types_by_node(name, ns)),
        "subscribe": names(node.get_subscriber_names_and_types_by_node(name, ns)),
        "reply": names(node.get_service_names_and_types_by_node(name, ns)),
        "request": names(node.get_client_names_and_types_by_node(name, ns)),
    }
    assert {_resolved(node, p.topic_name) for p in node.publishers} <= out["publish"]
    assert {_resolved(node, s.topic_name) for s in node.subscriptions} == out["subscribe"]
    assert {_resolved(node, s.srv_name, True) for s in node.services} <= out["reply"]
    return out


@pytest.fixture(scope="module")
def context(ros_env: dict[str, str]):
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    yield ctx
    rclpy.shutdown(context=ctx)


@pytest.mark.parametrize("enclave", sorted(ENCLAVES))
def test_the_policy_names_exactly_what_the_node_creates(
        context, enclave: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ROS_HOME", str(tmp_path))  # a save would go here (none is made)
    cls = ENCLAVES[enclave]
    node = cls(context=context, parameter_overrides=[Parameter("use_sim_time", value=True),
                                                     Parameter("odometry_timeout", value=0.0)])
    try:
        if cls is ManagedBackendNode:
            node.trigger_configure()
            node.trigger_activate()
            assert node._core.active
        created = created_interface(node)
    finally:
        node.destroy_node()
    policy = read_policy()[enclave]
    for service in STATE_SERVICES + ("stats", "set_parameters", "get_parameters"):
        assert f"/graph_slam_backend/{service}" in created["reply"]
    not_here = {"publish": {"/tf"} if tf2_ros is None else set()}
    for kind in ("publish", "subscribe", "reply", "request"):
        missing = created[kind] - policy[kind]
        assert not missing, f"{enclave}: the node's {kind} {sorted(missing)} not in the policy"
        absent = policy[kind] - created[kind]
        assert absent == not_here.get(kind, set()), (
            f"{enclave}: the policy's {kind} {sorted(absent)} not created by the node")


def test_the_policy_parses_as_sros2_reads_it() -> None:
    """Two enclaves; the managed one is the plain one plus the lifecycle interface."""
    policy = read_policy()
    assert sorted(policy) == sorted(ENCLAVES)
    plain, managed = policy["/graph_slam_backend"], policy["/graph_slam_backend_managed"]
    assert managed["publish"] - plain["publish"] == {"/graph_slam_backend/transition_event"}
    assert {s.rsplit("/", 1)[1] for s in managed["reply"] - plain["reply"]} == {
        "change_state", "get_available_states", "get_available_transitions", "get_state",
        "get_transition_graph"}
    assert expand("odometry", "/robot1", "slam") == "/robot1/odometry"
    assert expand("~/stats", "/robot1/", "slam") == "/robot1/slam/stats"
    assert expand("/tf", "/robot1", "slam") == "/tf"


def readme_section(title: str) -> str:
    text = (REPO_ROOT / "README.md").read_text(encoding="utf-8")
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start:] if end < 0 else text[start:end]


def test_the_readme_security_section_covers_the_policy_and_the_threats() -> None:
    section = readme_section("Security")
    for needed in ("ROS_SECURITY_ENABLE=true", "ROS_SECURITY_STRATEGY=Enforce",
                   "ROS_SECURITY_KEYSTORE", "ros2 security create_keystore",
                   "ros2 security create_enclave", "ros2 security create_permission",
                   "--enclave /graph_slam_backend", INSTALLED_POLICY,
                   "caller unknown", "saves_refused_foreign", "reset_archives"):
        assert needed in section, needed
    for enclave in ENCLAVES:
        assert f"`{enclave}`" in section, enclave
    for service in (*STATE_SERVICES, "stats", "set_parameters"):
        assert f"~/{service}" in section, service
    for topic in ("odometry", "loop_closure"):
        assert f"`{topic}`" in section, topic


def test_these_wheels_cannot_enforce_security(tmp_path: Path) -> None:
    """The README says the PyPI Fast DDS has no security libraries; once it has, test enforced.

    rcl finds the enclave (every file it looks for is there, as placeholders) and hands the
    security options to the middleware, which refuses them.
    """
    enclave = tmp_path / "keystore" / "enclaves" / "graph_slam_backend"
    enclave.mkdir(parents=True)
    for name in ("identity_ca.cert.pem", "cert.pem", "key.pem", "permissions_ca.cert.pem",
                 "governance.p7s", "permissions.p7s"):
        (enclave / name).write_text("placeholder\n")
    probe = ("import rclpy\n"
             "rclpy.init(args=['--ros-args', '--enclave', '/graph_slam_backend'])\n"
             "rclpy.create_node('security_probe')\n")
    env = {**os.environ, "ROS_SECURITY_ENABLE": "true", "ROS_SECURITY_STRATEGY": "Enforce",
           "ROS_SECURITY_KEYSTORE": str(tmp_path / "keystore")}
    done = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                          text=True, timeout=60)
    output = done.stdout + done.stderr
    assert "Found security directory" in output, output
    assert done.returncode != 0 and "doesn't have the security libraries" in output, output
