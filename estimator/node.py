"""The ROS 2 node ``attitude_estimator``: a thin rclpy wrapper around ``EstimatorCore``.

All estimation logic lives in :mod:`estimator.core` (the same adapter the offline replay
uses); this module only declares the parameters from the settings metadata, moves messages
between DDS and the core, publishes diagnostics and serves ``~/reset``.

Topics (REP 145, relative names, remappable):

- subscribes ``imu/data_raw`` (sensor_msgs/Imu) and, when ``use_mag``, ``imu/mag``
  (sensor_msgs/MagneticField), best effort (sensor data) or reliable per ``qos_reliability``;
- publishes ``attitude/pose`` (geometry_msgs/PoseStamped, stamp = the IMU stamp,
  frame_id = ``world_frame_id``), ``imu/data`` (the input Imu with orientation and its
  covariance filled in), ``/diagnostics`` (diagnostic_msgs/DiagnosticArray) and, with
  ``publish_tf``, ``/tf`` (tf2_msgs/TFMessage: world frame -> body frame); ``attitude/pose``
  and ``imu/data`` are reliable (or best effort, per ``output_reliability``), each written
  only while a subscription matches it (``node_io.Listened``);
- with a mounting (``mounting_*``) the orientation and the output Imu are the vehicle body's
  (``body_frame_id``), not the IMU's (:mod:`estimator.mounting`);
- serves ``~/reset`` (std_srvs/Trigger): re-initialise from the next samples.
"""

from dataclasses import fields, MISSING
import math
import sys

from estimator.diagnostics import RateCheck, status_name
from estimator.mounting import Mounting, world_frame_id
from estimator.params import is_standard_parameter
from estimator.settings import FilterSettings, NodeSettings, parameter_fields

NODE_NAME = 'attitude_estimator'
IMU_TOPIC = 'imu/data_raw'
MAG_TOPIC = 'imu/mag'
POSE_TOPIC = 'attitude/pose'
IMU_OUT_TOPIC = 'imu/data'
DIAGNOSTICS_TOPIC = '/diagnostics'
RESET_SERVICE = '~/reset'
SUBSCRIPTION_DEPTH = 50
OUTPUT_DEPTH = 100  # history of attitude/pose and imu/data (reliable)
TF_TOPIC = '/tf'

_FILTER_NAMES = frozenset(f.name for f in fields(FilterSettings))
_NODE_NAMES = frozenset(f.name for f in fields(NodeSettings))
_OUR_NAMES = _FILTER_NAMES | _NODE_NAMES


def _default(f):
    """Return the default value of settings field ``f`` (lists via their factory).

    A tuple default (an array parameter such as ``mag_soft_iron``) is returned as a list.
    """
    if f.default is MISSING and f.default_factory is not MISSING:
        return f.default_factory()
    return list(f.default) if isinstance(f.default, tuple) else f.default


def field_description(f):
    """Return the description of settings field ``f`` with its unit appended.

    :param f: a dataclass field of ``FilterSettings`` or ``NodeSettings``.
    """
    meta = f.metadata
    text = meta['description']
    if meta['unit']:
        text += f' [{meta["unit"]}]'
    return text


def parameter_descriptor(f):
    """Return the ``rcl_interfaces/ParameterDescriptor`` of settings field ``f``.

    Ranges become ``floating_point_range`` / ``integer_range`` (an open side is the type's
    extreme), string choices go into ``additional_constraints``, ``read_only`` is copied.

    :param f: a dataclass field of ``FilterSettings`` or ``NodeSettings``.
    """
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
    from rcl_interfaces.msg import ParameterType

    meta = f.metadata
    default = _default(f)
    d = ParameterDescriptor(name=f.name, description=field_description(f),
                            read_only=bool(meta['read_only']))
    lo, hi = meta['low'], meta['high']
    if isinstance(default, bool):
        d.type = ParameterType.PARAMETER_BOOL
    elif isinstance(default, int):
        d.type = ParameterType.PARAMETER_INTEGER
        if lo is not None or hi is not None:
            d.integer_range = [IntegerRange(
                from_value=int(lo) if lo is not None else -2 ** 63,
                to_value=int(hi) if hi is not None else 2 ** 63 - 1, step=0)]
    elif isinstance(default, float):
        d.type = ParameterType.PARAMETER_DOUBLE
        if lo is not None or hi is not None:
            d.floating_point_range = [FloatingPointRange(
                from_value=float(lo) if lo is not None else -sys.float_info.max,
                to_value=float(hi) if hi is not None else sys.float_info.max, step=0.0)]
    elif isinstance(default, str):
        d.type = ParameterType.PARAMETER_STRING
    elif isinstance(f.default, tuple):  # checked (length, finite, range) in the on-set callback
        d.type = ParameterType.PARAMETER_DOUBLE_ARRAY
    if meta['choices']:
        d.additional_constraints = 'one of: ' + ', '.join(meta['choices'])
    elif meta['unit']:
        d.additional_constraints = f'unit: {meta["unit"]}'
    return d


def usage():
    """Return the ``--help`` text: command line, topics, service and every parameter."""
    lines = [
        f'usage: {NODE_NAME} [--ros-args [--params-file FILE] [-p NAME:=VALUE ...] '
        '[-r FROM:=TO ...]]',
        '',
        'Quaternion indirect Kalman filter attitude estimator (ROS 2 node '
        f'"{NODE_NAME}").',
        '',
        'Topics (relative, remappable with -r):',
        f'  sub  {IMU_TOPIC:<16} sensor_msgs/Imu            best effort (or reliable, '
        'qos_reliability)',
        f'  sub  {MAG_TOPIC:<16} sensor_msgs/MagneticField  when use_mag',
        f'  pub  {POSE_TOPIC:<16} geometry_msgs/PoseStamped  stamp = IMU stamp, '
        'frame_id = world_frame_id',
        f'  pub  {IMU_OUT_TOPIC:<16} sensor_msgs/Imu            input with orientation '
        'and orientation_covariance',
        f'  pub  {DIAGNOSTICS_TOPIC:<16} diagnostic_msgs/DiagnosticArray  every '
        'diagnostics_period',
        f'  pub  {TF_TOPIC:<16} tf2_msgs/TFMessage         with publish_tf: world frame -> '
        'body frame',
        f'  srv  {RESET_SERVICE:<16} std_srvs/Trigger           re-initialise from the '
        'next samples',
        '',
        'Parameters (name, default, unit/range; * = read-only, start-up only):',
    ]
    for f in parameter_fields():
        meta = f.metadata
        default = _default(f)
        extra = []
        if meta['unit']:
            extra.append(meta['unit'])
        if meta['low'] is not None or meta['high'] is not None:
            extra.append(f'[{meta["low"]}, {meta["high"]}]')
        if meta['choices']:
            extra.append('{' + '|'.join(meta['choices']) + '}')
        ro = '*' if meta['read_only'] else ' '
        val = str(default).lower() if isinstance(default, bool) else repr(default)
        lines.append(f'  {ro}{f.name:<26} {val:<12} {"  ".join(extra)}')
        lines.append(f'      {meta["description"]}')
    lines += ['', '--parameter-table prints the parameters as a Markdown table (README).',
              'Exits 0 on SIGINT/SIGTERM.']
    return '\n'.join(lines)


def parameter_table():
    """Return the Markdown table of every parameter (the README's, generated from settings)."""
    rows = ['| parameter | default | unit | range or choices | set at run time | description |',
            '|---|---|---|---|---|---|']
    for f in parameter_fields():
        meta = f.metadata
        default = _default(f)
        if isinstance(default, bool):
            val = str(default).lower()
        elif isinstance(default, float):
            val = f'{default:g}'
        elif isinstance(default, list):
            val = '[' + ', '.join(f'{v:g}' for v in default) + ']'
        else:
            val = str(default)
        if meta['choices']:
            rng = ', '.join(meta['choices'])
        elif meta['low'] is not None or meta['high'] is not None:
            lo = '-inf' if meta['low'] is None else f'{meta["low"]:g}'
            hi = 'inf' if meta['high'] is None else f'{meta["high"]:g}'
            rng = f'[{lo}, {hi}]'
        else:
            rng = ''
        runtime = 'no (start-up)' if meta['read_only'] else 'yes'
        rows.append(f'| `{f.name}` | `{val}` | {meta["unit"]} | {rng} | {runtime} | '
                    f'{meta["description"]} |')
    return '\n'.join(rows)


def _make_node_class():
    """Build the rclpy node class (rclpy is imported only when the node runs)."""
    import rclpy
    from rclpy.event_handler import PublisherEventCallbacks
    from rclpy.node import Node
    from rclpy.qos import HistoryPolicy, QoSDurabilityPolicy, QoSProfile
    from rcl_interfaces.msg import SetParametersResult
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import Imu, MagneticField
    from std_srvs.srv import Trigger

    from estimator.core import EstimatorCore
    from estimator.node_io import (Listened, ObjectCodec, PublishGate, RawCodec,
                                   reliability_policy)
    from estimator.settings import settings_from_parameters

    class AttitudeEstimatorNode(Node):
        """The node ``attitude_estimator``; see the module docstring for its interface."""

        def __init__(self, **kwargs):
            """Declare the parameters, build the core and create the ROS interfaces.

            :param kwargs: passed to ``rclpy.node.Node`` (e.g. ``parameter_overrides``).
            :raises ValueError: when the start-up parameters are invalid.
            """
            super().__init__(NODE_NAME, **kwargs)
            self._coerce_integer_overrides()
            for f in parameter_fields():
                self.declare_parameter(f.name, _default(f), parameter_descriptor(f))
            unknown = sorted(n for n in getattr(self, '_parameter_overrides', None) or {}
                             if n not in _OUR_NAMES and not is_standard_parameter(n))
            if unknown:
                self.get_logger().warning(
                    f'ignoring unknown parameter(s): {", ".join(unknown)} (see --help)')
            values = {name: self.get_parameter(name).value for name in _OUR_NAMES}
            filter_settings, node_settings = settings_from_parameters(values)
            self._core = EstimatorCore(filter_settings, node_settings)
            self._node_settings = node_settings
            self.add_on_set_parameters_callback(self._on_set_parameters)
            self.add_post_set_parameters_callback(self._after_set_parameters)

            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=SUBSCRIPTION_DEPTH,
                             reliability=reliability_policy(node_settings.qos_reliability),
                             durability=QoSDurabilityPolicy.VOLATILE)
            # 0.1 s of history at 1 kHz: a reliable subscriber (a recorder) that falls behind
            # under load gets what DDS must send again (depth 10 lost estimates in tests).
            out_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=OUTPUT_DEPTH,
                                 reliability=reliability_policy(
                                     node_settings.output_reliability),
                                 durability=QoSDurabilityPolicy.VOLATILE)
            # An output nobody subscribes to is not serialised nor written (Listened).
            self._pose_listened, self._imu_listened = Listened(), Listened()
            self._pose_pub = self.create_publisher(
                PoseStamped, POSE_TOPIC, out_qos, event_callbacks=PublisherEventCallbacks(
                    matched=self._pose_listened.on_matched))
            self._imu_pub = self.create_publisher(
                Imu, IMU_OUT_TOPIC, out_qos, event_callbacks=PublisherEventCallbacks(
                    matched=self._imu_listened.on_matched))
            self._pose_listened.publisher = self._pose_pub
            self._imu_listened.publisher = self._imu_pub
            self._diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
            self._mag_msg_class = MagneticField
            self._qos = qos
            self._gate = PublishGate()
            self._clock_handle = self.get_clock().handle
            # The raw path publishes bytes through rclpy's publisher handle: what
            # Publisher.publish does for bytes, without its type checks (a few us each), but
            # inside the handle's guard as it does: a node destroyed while another thread
            # publishes then raises InvalidHandle instead of freeing the publisher under it.
            self._pose_handle = self._pose_pub.handle
            self._imu_handle = self._imu_pub.handle
            # Both paths subscribe raw: rclpy deserialising in the executor would raise out of
            # spin on bytes that do not decode; the codecs count and drop them instead.
            from rclpy.serialization import deserialize_message

            self._raw = None
            if node_settings.message_path == 'raw':
                self._raw = RawCodec(world_frame_id(filter_settings.world_frame,
                                                    node_settings.world_frame_id),
                                     deserialize_message, Imu, MagneticField)
                self._raw.bind_estimate(self._core.orientation_view,
                                        self._core.orientation_covariance_view)
                self._codec = self._raw
            else:
                self._codec = ObjectCodec(deserialize_message, Imu, MagneticField)
            self._raw_logged = (None, 0)  # (node time, undecodable count) of the last line
            # The magnetometer subscription is created first: when an IMU and a magnetometer
            # message are ready in the same wait, the executor takes them in creation order,
            # so a magnetometer sample sent before an IMU sample is used before it.
            self._mag_sub = None
            if filter_settings.use_mag:
                self._mag_sub = self._subscribe_mag()
            raw = self._raw is not None
            self._imu_sub = self.create_subscription(
                Imu, IMU_TOPIC, self._on_imu_raw if raw else self._on_imu_object, qos,
                raw=True)
            self._reset_srv = self.create_service(Trigger, RESET_SERVICE, self._on_reset)
            self._diag_timer = self.create_timer(node_settings.diagnostics_period,
                                                 self._publish_diagnostics)
            self._world_frame_id = world_frame_id(filter_settings.world_frame,
                                                  node_settings.world_frame_id)
            self._mounting = Mounting.from_settings(node_settings)
            self._rate_check = RateCheck.from_settings(node_settings)
            self._diag_name = status_name(self.get_fully_qualified_name())
            self._tf_pub, self._tf_classes = self._tf_publisher(node_settings.publish_tf)
            # The raw path's byte templates hold the IMU frame's outputs without /tf.
            self._objects_out = not self._mounting.is_identity or self._tf_pub is not None
            self._msg_classes = (DiagnosticArray, DiagnosticStatus, KeyValue, PoseStamped)
            self.get_logger().info(
                f'{NODE_NAME}: world_frame={filter_settings.world_frame}, '
                f'use_mag={filter_settings.use_mag}, qos={node_settings.qos_reliability}, '
                f'message_path={node_settings.message_path}, '
                f'subscribed to {self.resolve_topic_name(IMU_TOPIC)}'
                + (f' and {self.resolve_topic_name(MAG_TOPIC)}' if self._mag_sub else ''))

        def _tf_publisher(self, publish_tf):
            """Return the ``/tf`` publisher and message classes, or (None, None) when off.

            :raises ValueError: when ``publish_tf`` is set and tf2_msgs is not importable.
            """
            if not publish_tf:
                return None, None
            try:
                from geometry_msgs.msg import TransformStamped
                from tf2_msgs.msg import TFMessage
            except ImportError as exc:
                raise ValueError(
                    'publish_tf: true needs the ROS package tf2_msgs (rosdep key tf2_msgs, '
                    f'Debian ros-jazzy-tf2-msgs), which is not importable here ({exc}); '
                    'install it or set publish_tf: false') from None
            # tf2's /tf: what tf2_ros.TransformBroadcaster creates (reliable, depth 100).
            return self.create_publisher(TFMessage, TF_TOPIC, 100), (TFMessage, TransformStamped)

        @property
        def core(self):
            """Return the node's ``EstimatorCore``."""
            return self._core

        def _coerce_integer_overrides(self):
            """Turn integer overrides of float parameters (``gravity: 10``) into floats.

            Integer arrays of double-array parameters (``mag_hard_iron: [0, 0, 0]``) too.
            """
            overrides = getattr(self, '_parameter_overrides', None)
            if not isinstance(overrides, dict):
                return
            for f in parameter_fields():
                p = overrides.get(f.name)
                default = _default(f)
                if p is not None and isinstance(default, float) and \
                        p.type_ == rclpy.Parameter.Type.INTEGER:
                    overrides[f.name] = rclpy.Parameter(f.name, value=float(p.value))
                elif p is not None and isinstance(default, list) and \
                        p.type_ == rclpy.Parameter.Type.INTEGER_ARRAY:
                    overrides[f.name] = rclpy.Parameter(f.name,
                                                        value=[float(v) for v in p.value])

        # -- parameters ------------------------------------------------------------------

        def _on_set_parameters(self, params):
            """Validate the whole change set and apply it to the running filter.

            rclpy calls this after its descriptor checks (type, range, read-only) and stores
            the values only when it succeeds; it is the last check, so applying here (the
            core applies all or nothing) keeps the stored values and the filter in step.
            """
            changes = {}
            for p in params:
                if p.name not in _OUR_NAMES:
                    continue
                value = p.value
                if isinstance(value, float) and not math.isfinite(value):
                    return SetParametersResult(
                        successful=False,
                        reason=f'{p.name} must be finite, got {value!r}')
                changes[p.name] = value
            if not changes:
                return SetParametersResult(successful=True)
            ok, reason = self._core.set_parameters(changes)
            if not ok:
                return SetParametersResult(successful=False, reason=reason)
            return SetParametersResult(successful=True, reason=reason or '')

        def _after_set_parameters(self, params):
            """Follow stored changes the node itself uses: diagnostics period, use_mag."""
            for p in params:
                if p.name == 'use_mag' and p.value and self._mag_sub is None:
                    self._mag_sub = self._subscribe_mag()
                if p.name == 'diagnostics_period':
                    self._diag_timer.cancel()
                    self.destroy_timer(self._diag_timer)
                    self._diag_timer = self.create_timer(float(p.value),
                                                         self._publish_diagnostics)
            names = ', '.join(f'{p.name}={p.value!r}' for p in params if p.name in _OUR_NAMES)
            if names:
                self.get_logger().info(f'parameters applied: {names}')

        # -- messages --------------------------------------------------------------------

        def _log_core(self):
            """Log the core's queued lines about bad input (already rate-limited per reason).

            The core keeps one throttle per reason (``log_throttle_period``) and counts what a
            line stands for; rclpy's ``throttle_duration_sec`` keys on the call site, so it
            would let one reason hide every other.
            """
            for level, reason, text in self._core.pop_log():
                if level >= 2:
                    self.get_logger().error(f'{reason}: {text}')
                else:
                    self.get_logger().warning(f'{reason}: {text}')

        def _subscribe_mag(self):
            """Create the magnetometer subscription of the node's message path."""
            return self.create_subscription(
                self._mag_msg_class, MAG_TOPIC, self._on_mag_raw, self._qos, raw=True)

        def _now_ns(self):
            """Return the node clock's time in int ns (``get_clock().now()`` without a Time)."""
            return self._clock_handle.get_now().nanoseconds

        def _on_mag(self, msg):
            self._core.on_mag(msg, now_ns=self._now_ns())
            self._log_core()

        def _on_mag_raw(self, data):
            msg = self._codec.mag(data)
            if msg is None:
                self._log_raw()
                return
            self._on_mag(msg)

        def _estimate(self, msg):
            """Filter one IMU message; return its estimate when it is to be published."""
            est = self._core.on_imu(msg, now_ns=self._now_ns())
            self._log_core()
            if est is None:
                return None
            ns = self._core.node_settings
            if not self._gate.due(est.stamp_ns, ns.publish_every_n, ns.publish_max_rate):
                return None
            return est

        def _on_imu_raw(self, data):
            raw = self._raw
            got = None if self._objects_out else raw.imu_sample(data)
            if got is None:  # another layout, a mounting or /tf: as messages
                self._on_imu_raw_messages(data)
                return
            core = self._core
            estimated = core.step_imu(*got, now_ns=self._clock_handle.get_now().nanoseconds)
            if core.has_log:
                self._log_core()
            ns = core.node_settings
            if not estimated or not self._gate.due(got[0], ns.publish_every_n,
                                                   ns.publish_max_rate):
                return
            if self._pose_listened.any():
                with self._pose_handle:
                    self._pose_handle.publish_raw(raw.pose_of(data))
            if self._imu_listened.any():
                with self._imu_handle:
                    self._imu_handle.publish_raw(raw.imu_of(data))

        def _on_imu_raw_messages(self, data):
            """Filter and publish raw Imu bytes through message objects (the general case)."""
            raw = self._raw
            msg = raw.imu(data)
            if msg is None:
                self._log_raw()
                return
            est = self._estimate(msg)
            if est is None:
                return
            if msg is raw.imu_view:
                # The standard layout with a mounting (it changes the output Imu's readings and
                # frame) or /tf (a message of its own): the input decoded once more by rclpy.
                msg = raw.deserialize_imu(data)
            self._publish(msg, est)

        def _log_raw(self):
            """Log undecodable raw messages: at most one line per log_throttle_period."""
            counts = self._codec.counts
            total = counts['imu_undecodable'] + counts['mag_undecodable']
            at, logged = self._raw_logged
            now = self._now_ns()
            if at is not None and \
                    now - at < self._core.node_settings.log_throttle_period * 1e9:
                return
            self._raw_logged = (now, total)
            self.get_logger().warning(
                f'{total - logged} undecodable message(s) dropped since the last such line '
                f'({counts["imu_undecodable"]} Imu, {counts["mag_undecodable"]} MagneticField '
                f'in all); the last: {self._codec.last_error}')

        def _on_imu_object(self, data):
            msg = self._codec.imu(data)
            if msg is None:
                self._log_raw()
                return
            self._on_imu(msg)

        def _on_imu(self, msg):
            est = self._estimate(msg)
            if est is not None:
                self._publish(msg, est)

        def _publish(self, msg, est):
            """Publish the pose, the output Imu (and /tf) of an estimate as rclpy messages.

            :param msg: the input ``sensor_msgs/Imu`` (rclpy class; reused as the output).
            :param est: its ``ImuEstimate`` (the IMU frame's; the mounting is applied here).
            """
            est = self._mounting.estimate(est)  # the body frame's (identity: the IMU's)
            q = est.orientation
            pose = self._msg_classes[3]()
            pose.header.stamp = msg.header.stamp
            pose.header.frame_id = self._world_frame_id
            o = pose.pose.orientation
            o.x, o.y, o.z, o.w = float(q[0]), float(q[1]), float(q[2]), float(q[3])
            if self._pose_listened.any():
                self._pose_pub.publish(pose)
            if self._imu_listened.any():
                self._publish_imu(msg, est)
            self._publish_tf(msg, est, o)

        def _publish_imu(self, msg, est):
            """Publish the output Imu: the input message with the estimate written into it.

            :param msg: the input ``sensor_msgs/Imu`` (rclpy class; reused as the output).
            :param est: its ``ImuEstimate`` in the body frame.
            """
            q = est.orientation
            out = msg
            out.orientation.x, out.orientation.y = float(q[0]), float(q[1])
            out.orientation.z, out.orientation.w = float(q[2]), float(q[3])
            out.orientation_covariance = [float(v) for v in est.orientation_covariance]
            if not self._mounting.is_identity:
                w, a = est.angular_velocity, est.linear_acceleration
                out.angular_velocity.x, out.angular_velocity.y = float(w[0]), float(w[1])
                out.angular_velocity.z = float(w[2])
                out.linear_acceleration.x, out.linear_acceleration.y = float(a[0]), float(a[1])
                out.linear_acceleration.z = float(a[2])
                out.angular_velocity_covariance = [
                    float(v) for v in est.angular_velocity_covariance]
                out.linear_acceleration_covariance = [
                    float(v) for v in est.linear_acceleration_covariance]
            out.header.frame_id = est.frame_id
            self._imu_pub.publish(out)

        def _publish_tf(self, msg, est, o):
            """Publish the estimate's world -> body transform on ``/tf`` when ``publish_tf``.

            :param msg: the input ``sensor_msgs/Imu`` (its header stamp is the transform's).
            :param est: its ``ImuEstimate`` in the body frame (the child frame's id).
            :param o: the pose's orientation (geometry_msgs/Quaternion, world <- body).
            """
            if self._tf_pub is not None:
                tf_message, transform_stamped = self._tf_classes
                t = transform_stamped()
                t.header.stamp = msg.header.stamp
                t.header.frame_id = self._world_frame_id
                t.child_frame_id = est.frame_id
                r = t.transform.rotation
                r.x, r.y, r.z, r.w = o.x, o.y, o.z, o.w
                self._tf_pub.publish(tf_message(transforms=[t]))

        def _on_reset(self, request, response):
            self._core.reset()
            response.success = True
            response.message = 'filter reset; re-initialising from the next samples'
            self.get_logger().info(response.message)
            return response

        def _publish_diagnostics(self):
            diagnostic_array, diagnostic_status, key_value, _ = self._msg_classes
            now = self.get_clock().now()
            report = self._rate_check.apply(self._core.diagnostic_status(now.nanoseconds),
                                            self._core.imu_count, now.nanoseconds)
            status = diagnostic_status()
            status.level = bytes([int(report.level)])
            status.name = self._diag_name
            status.message = str(report.message)
            status.hardware_id = self.get_fully_qualified_name()
            status.values = [key_value(key=str(k), value=str(v))
                             for k, v in list(report.values)
                             + self._io_diagnostics(now.nanoseconds)]
            arr = diagnostic_array()
            arr.header.stamp = now.to_msg()
            arr.status = [status]
            self._diag_pub.publish(arr)

        def _io_diagnostics(self, now_ns):
            """Return the node's own diagnostics values: publish rate, raw-path counts."""
            rate = self._gate.rate(now_ns)
            values = [('publish_rate', 'nan' if math.isnan(rate) else f'{rate:.6g}'),
                      ('published', self._gate.published),
                      ('message_path', self._core.node_settings.message_path),
                      # Matched on the node's side: a subscriber seen in the graph can still
                      # miss the first estimates until these count it.
                      ('pose_subscribers', self._pose_pub.get_subscription_count()),
                      ('imu_subscribers', self._imu_pub.get_subscription_count())]
            values += sorted(self._codec.counts.items())
            return values

    return AttitudeEstimatorNode


_NODE_CLASS = None


def node_class():
    """Return the node class ``AttitudeEstimatorNode`` (imports rclpy on first use)."""
    global _NODE_CLASS
    if _NODE_CLASS is None:
        _NODE_CLASS = _make_node_class()
    return _NODE_CLASS


def main(args=None):
    """Run the node until SIGINT/SIGTERM; ``--help`` prints usage without starting ROS.

    :param args: command line arguments without the program name (default ``sys.argv``'s);
        ROS arguments follow ``--ros-args``.
    :returns: the exit code: 0 after a clean shutdown, 1 when the start-up parameters are
        invalid.
    """
    argv = sys.argv[1:] if args is None else list(args)
    user_args = argv[:argv.index('--ros-args')] if '--ros-args' in argv else argv
    if '-h' in user_args or '--help' in user_args:
        print(usage())
        return 0
    if '--parameter-table' in user_args:
        print(parameter_table())
        return 0

    import rclpy
    from rclpy.executors import ExternalShutdownException

    from estimator.node_io import make_executor, spin

    rclpy.init(args=[sys.argv[0] if sys.argv else NODE_NAME] + argv)
    node = None
    code = 0
    try:
        try:
            node = node_class()()
        except ValueError as exc:
            print(f'{NODE_NAME}: invalid parameters: {exc}', file=sys.stderr)
            return 1
        except Exception as exc:  # rclpy's parameter exceptions (type or range)
            if type(exc).__module__.startswith('rclpy'):
                print(f'{NODE_NAME}: invalid parameters: {exc}', file=sys.stderr)
                return 1
            raise
        spin(node, make_executor(node.core.node_settings.executor))
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
