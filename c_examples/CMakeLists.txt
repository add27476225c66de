# The C examples, built against the *installed* diffmpc package exactly as a user's project
# would: cmake -S c_examples -B build/c_examples -DCMAKE_PREFIX_PATH=<install prefix>.
cmake_minimum_required(VERSION 3.16)
project(diffmpc_examples LANGUAGES C)

find_package(diffmpc 0.1 CONFIG REQUIRED)
find_package(Threads REQUIRED)
message(STATUS "diffmpc ${diffmpc_VERSION} (ABI ${diffmpc_ABI_VERSION}) from ${diffmpc_DIR}")

set(CMAKE_C_STANDARD 11)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS OFF)

enable_testing()
foreach(example linear_example hostile_caller threads ipf_mpc custom_term options_v1
        save_restore)
  add_executable(${example} ${example}.c)
  target_compile_options(${example} PRIVATE -Wall -Wextra -Wpedantic -Werror)
  target_link_libraries(${example} PRIVATE diffmpc::diffmpc m)
endforeach()
foreach(example linear_example hostile_caller threads custom_term options_v1)
  add_test(NAME ${example} COMMAND ${example})
endforeach()
target_link_libraries(threads PRIVATE Threads::Threads)
# A controller restart: three snapshots written to a file, restored into fresh objects, the
# loop continuing bit for bit (issue 17).
add_test(NAME save_restore
         COMMAND save_restore ${CMAKE_CURRENT_BINARY_DIR}/save_restore.snapshot)
# The paper's accelerator experiment (11 closed-loop steps on the IPF beamline), checked against
# the paper's result; its CSV files land in the build directory (figures: python -m diffmpc.plots).
add_test(NAME ipf_mpc COMMAND ipf_mpc --check --quiet --out ${CMAKE_CURRENT_BINARY_DIR})

# The paper's fluid loop (Sec. V), shortened for CTest: 3 cycles on swimmer-small (64²) with one
# gait step per cycle and diffmpc's solvers (quasi-Newton gait, Levenberg-Marquardt on log eta
# after every cycle); asserts eta-hat within 1% and the residual below 1e-3 of P_osc, and writes
# its CSV into the build tree (figure: python -m diffmpc.plots). The full experiment: swimmer_mpc --cycles 30.
add_executable(swimmer_mpc swimmer_mpc.c)
target_compile_options(swimmer_mpc PRIVATE -Wall -Wextra -Wpedantic -Werror)
target_link_libraries(swimmer_mpc PRIVATE diffmpc::diffmpc m)
add_test(NAME swimmer_mpc COMMAND swimmer_mpc --plant swimmer-small --cycles 3 --variant diffmpc
         --gait-steps 1 --estimate-every 1 --check --quiet --out ${CMAKE_CURRENT_BINARY_DIR})

# The EPICS Channel Access example (c_examples/epics): only where a Python with the epicscorelibs
# and softioc wheels is found (pip install -r c_examples/epics/requirements.txt), else skipped.
find_package(Python3 COMPONENTS Interpreter)
set(EPICS_PYTHON "${Python3_EXECUTABLE}" CACHE FILEPATH "Python with epicscorelibs and softioc")
if(EPICS_PYTHON)
  execute_process(COMMAND "${EPICS_PYTHON}" -c "import epicscorelibs.path, softioc, numpy"
                  RESULT_VARIABLE epics_import OUTPUT_QUIET ERROR_QUIET)
endif()
if(EPICS_PYTHON AND epics_import EQUAL 0)
  add_subdirectory(epics)
else()
  message(STATUS "EPICS example skipped: no Python with epicscorelibs, softioc and numpy "
                 "(pip install -r c_examples/epics/requirements.txt, or set -DEPICS_PYTHON=...)")
endif()

# Bring your own plant (issue 16): a stirred-tank reactor written as C callbacks with a hand-written
# VJP, checked with dmpc_plant_check_gradient, then under MPC while the estimator learns its
# heat-transfer coefficient; asserts C_A within 1 % of the set point and UA-hat within 1 %.
add_executable(user_plant user_plant.c)
target_compile_options(user_plant PRIVATE -Wall -Wextra -Wpedantic -Werror)
target_link_libraries(user_plant PRIVATE diffmpc::diffmpc m)
add_test(NAME user_plant COMMAND user_plant --quiet)
