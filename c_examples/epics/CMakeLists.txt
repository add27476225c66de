# The EPICS example: a Channel Access controller (C, libca from the epicscorelibs wheel) running
# the paper's IPF loop against a soft IOC (pythonSoftIOC) that simulates the beamline with
# diffmpc's own plant. Included by ../CMakeLists.txt only when EPICS_PYTHON imports
# epicscorelibs and softioc (pip install -r requirements.txt).

execute_process(
  COMMAND "${EPICS_PYTHON}" -c "import epicscorelibs.path as p; print(p.include_path); print(p.lib_path)"
  OUTPUT_VARIABLE epics_paths OUTPUT_STRIP_TRAILING_WHITESPACE)
string(REPLACE "\n" ";" epics_paths "${epics_paths}")
list(GET epics_paths 0 EPICS_INCLUDE_DIR)
list(GET epics_paths 1 EPICS_LIB_DIR)
find_library(EPICS_CA_LIBRARY ca PATHS "${EPICS_LIB_DIR}" NO_DEFAULT_PATH REQUIRED)
find_library(EPICS_COM_LIBRARY Com PATHS "${EPICS_LIB_DIR}" NO_DEFAULT_PATH REQUIRED)
message(STATUS "EPICS example: libca from ${EPICS_LIB_DIR}")

add_executable(ipf_ca_controller ipf_ca_controller.c)
target_compile_options(ipf_ca_controller PRIVATE -Wall -Wextra -Wpedantic -Werror)
# SYSTEM: EPICS's own headers are not held to our warning flags.
target_include_directories(ipf_ca_controller SYSTEM PRIVATE "${EPICS_INCLUDE_DIR}"
                           "${EPICS_INCLUDE_DIR}/os/Linux" "${EPICS_INCLUDE_DIR}/compiler/gcc")
target_link_libraries(ipf_ca_controller PRIVATE diffmpc::diffmpc ${EPICS_CA_LIBRARY} ${EPICS_COM_LIBRARY} m)
set_target_properties(ipf_ca_controller PROPERTIES BUILD_RPATH "${EPICS_LIB_DIR}")

set(driver "${CMAKE_CURRENT_SOURCE_DIR}/run_loop.sh")
set(common --controller $<TARGET_FILE:ipf_ca_controller> --python "${EPICS_PYTHON}"
           --lib $<TARGET_FILE:diffmpc::diffmpc> --log "${CMAKE_CURRENT_BINARY_DIR}")
# The true beam the IOC simulates (its default), for checking the estimate.
set(beam 0.75,1.3,1.25,0.8)

# The loop with diffmpc's solvers (quasi-Newton MPC, Levenberg-Marquardt): sigma_d reaches the
# 10 mm set point and theta-hat the true beam (tolerances: README.md).
add_test(NAME epics_loop
         COMMAND "${driver}" --mode loop --port 15064 ${common} --
                 --variant diffmpc --check --check-beam ${beam} --target-tol-mm 0.5 --theta-tol 0.05 --theta-sigmas 4
                 --csv "${CMAKE_CURRENT_BINARY_DIR}/epics_loop_diffmpc.csv")
# A screen retracted during one reading (issue 17): the controller sees its IN flag at 0, pushes
# that record with the screen's two sizes masked, and the loop still meets the same checks.
add_test(NAME epics_screen_retracted
         COMMAND "${driver}" --mode loop --port 15104 --retract B@5
                 --expect "screen B retracted, its 2 sizes masked" ${common} --
                 --variant diffmpc --check --check-beam ${beam} --target-tol-mm 0.5 --theta-tol 0.05 --theta-sigmas 4)
# No IOC on the port: a clear message and exit code 3 within seconds.
add_test(NAME epics_no_ioc COMMAND "${driver}" --mode no-ioc --port 15074 ${common} -- --variant diffmpc)
# The IOC SIGKILLed after its 4th reading: a clear message and exit code 4.
add_test(NAME epics_ioc_killed
         COMMAND "${driver}" --mode kill-mid-run --port 15084 --kill-after-reading 4 ${common} -- --variant diffmpc)
# The IOC SIGSTOPped after its 4th reading (connected, silent): exit code 5 on the 2 s reading
# timeout, never a hang.
add_test(NAME epics_ioc_frozen
         COMMAND "${driver}" --mode freeze-mid-run --port 15094 --kill-after-reading 4 ${common} --
                 --variant diffmpc --reading-timeout 2)
set_tests_properties(epics_loop epics_screen_retracted epics_no_ioc epics_ioc_killed epics_ioc_frozen
                     PROPERTIES TIMEOUT 360)
