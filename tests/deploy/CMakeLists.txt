# deploy_tests: tests/deploy/test_deploy.py (Debian's python3 + python3-yaml, unittest) on this
# build's vla-server, vla-client and vla-health-probe (staged by deploy/docker/stage.sh), a real
# Prometheus and promtool (Debian's prometheus). ~20-40 s.
add_test(NAME deploy_tests COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/test_deploy.py -v)
set_tests_properties(deploy_tests PROPERTIES
  TIMEOUT 180
  ENVIRONMENT "VLA_SOURCE_DIR=${CMAKE_SOURCE_DIR};VLA_BINARY_DIR=${CMAKE_BINARY_DIR}")
