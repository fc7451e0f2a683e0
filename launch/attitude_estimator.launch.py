"""Launch the attitude estimator: ``ros2 launch estimator attitude_estimator.launch.py``.

Arguments (``name:=value``):

- ``params_file``: parameter file (default: the installed ``config/estimator.yaml``);
- ``namespace``: the node's namespace (default: none); its relative topics follow it;
- ``imu_topic``: where the IMU (sensor_msgs/Imu) comes from (default ``imu/data_raw``);
- ``mag_topic``: where the magnetometer (sensor_msgs/MagneticField) comes from (default
  ``imu/mag``);
- ``use_sim_time``: follow ``/clock`` (default ``false``), e.g. with ``ros2 bag play --clock``.

Example: ``ros2 launch estimator attitude_estimator.launch.py namespace:=auv
imu_topic:=/auv/xsens/imu mag_topic:=/auv/xsens/mag params_file:=my_auv.yaml``.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare

ARGUMENTS = (
    ('params_file', PathJoinSubstitution([FindPackageShare('estimator'), 'config',
                                          'estimator.yaml']),
     'ROS 2 parameter file of the node'),
    ('namespace', '', 'namespace of the node and its relative topics'),
    ('imu_topic', 'imu/data_raw', 'sensor_msgs/Imu input topic'),
    ('mag_topic', 'imu/mag', 'sensor_msgs/MagneticField input topic'),
    ('use_sim_time', 'false', 'use the /clock topic as the node clock'),
)


def generate_launch_description():
    """Return the launch description: the arguments and the ``attitude_estimator`` node."""
    declared = [DeclareLaunchArgument(name, default_value=default, description=text)
                for name, default, text in ARGUMENTS]
    node = Node(
        package='estimator',
        executable='attitude_estimator',
        name='attitude_estimator',
        namespace=LaunchConfiguration('namespace'),
        parameters=[LaunchConfiguration('params_file'),
                    {'use_sim_time': ParameterValue(LaunchConfiguration('use_sim_time'),
                                                    value_type=bool)}],
        remappings=[('imu/data_raw', LaunchConfiguration('imu_topic')),
                    ('imu/mag', LaunchConfiguration('mag_topic'))],
        output='screen',
        emulate_tty=True,
    )
    return LaunchDescription(declared + [node])
