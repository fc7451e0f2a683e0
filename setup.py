"""Package set-up for the ament_python package ``estimator``."""

from glob import glob
import os

from setuptools import Extension, find_packages, setup

package_name = 'estimator'
here = os.path.dirname(os.path.abspath(__file__))
filter_dir = os.path.join(here, 'estimator', 'filter')

# The filter's C99 kernel. Absolute source paths: colcon builds from another directory,
# where relative Extension sources are not found. No -march=native: the build must run on any
# machine of the architecture (the batch loop's AVX2 lane code is compiled beside the SSE2 one
# with a function attribute and chosen at run time, _lanes.h). -O3 (the vectoriser) with
# -ffp-contract=off and without -ffast-math keeps IEEE arithmetic: the NaN checks and the
# reference's rounding hold; -fno-trapping-math only drops the floating-point exception flags
# (never read) so that lane selects need no branch, it changes no result.
kernel = Extension(
    'estimator.filter._kernel',
    sources=[os.path.join(filter_dir, '_kernel.c')],
    include_dirs=[filter_dir],
    depends=[os.path.join(filter_dir, name) for name in ('layout.h', '_lanes.h')],
    extra_compile_args=['-std=c99', '-O3', '-fno-math-errno', '-ffp-contract=off',
                        '-fno-trapping-math', '-Wall'],
)

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    ext_modules=[kernel],
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.json')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools'],
    # Ray for `estimator evaluate/tune --ray` (pip install '.[cluster]'); never the node's.
    extras_require={'cluster': ['ray==2.61.0']},
    zip_safe=False,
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
