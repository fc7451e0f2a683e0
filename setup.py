"""Package set-up for the ament_python package ``estimator``."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'estimator'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
    ],
    install_requires=['setuptools'],
    # Ray for `estimator evaluate/tune --ray` (pip install '.[cluster]'); never the node's.
    extras_require={'cluster': ['ray==2.61.0']},
    zip_safe=True,
    maintainer='estimator maintainers',
    maintainer_email='estimator@example.com',
    description='Quaternion indirect Kalman filter for AUV attitude (ROS 2 Jazzy).',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'attitude_estimator = estimator.node:main',
            'estimator = estimator.cli:main',
        ],
    },
)
