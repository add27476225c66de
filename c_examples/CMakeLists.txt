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
foreach(example linear_example hostile_caller threads ipf_mpc custom_term options_v1)
  add_executable(${example} ${example}.c)
  target_compile_options(${example} PRIVATE -Wall -Wextra -Wpedantic -Werror)
  target_link_libraries(${example} PRIVATE diffmpc::diffmpc m)
endforeach()
foreach(example linear_example hostile_caller threads custom_term options_v1)
  add_test(NAME ${example} COMMAND ${example})
endforeach()
target_link_libraries(threads PRIVATE Threads::Threads)
# The paper's accelerator experiment (11 closed-loop steps on the IPF beamline), checked against
# the paper's result; its CSV and SVG figures land in the build directory.
add_test(NAME ipf_mpc COMMAND ipf_mpc --check --quiet --out ${CMAKE_CURRENT_BINARY_DIR})

# The paper's fluid loop (Sec. V), shortened for CTest: 3 cycles on swimmer-small (64²) with one
# gait step per cycle and diffmpc's solvers (quasi-Newton gait, Levenberg-Marquardt on log eta
# after every cycle); asserts eta-hat within 1% and the residual below 1e-3 of P_osc, and writes
# CSV and the figure (SVG) into the build tree. The full experiment: swimmer_mpc --cycles 30.
add_executable(swimmer_mpc swimmer_mpc.c)
target_compile_options(swimmer_mpc PRIVATE -Wall -Wextra -Wpedantic -Werror)
target_link_libraries(swimmer_mpc PRIVATE diffmpc::diffmpc m)
add_test(NAME swimmer_mpc COMMAND swimmer_mpc --plant swimmer-small --cycles 3 --variant diffmpc
         --gait-steps 1 --estimate-every 1 --check --quiet --out ${CMAKE_CURRENT_BINARY_DIR})
