cmake_minimum_required(VERSION 3.16)
project(snd_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

# The PyPI ROS wheels export include directories of the machine they were built on (/opt/python/...).
# Drop non-existent directories from every imported target instead of touching the system.
function(snd_msgs_filter_missing_includes)
  get_property(_targets DIRECTORY PROPERTY IMPORTED_TARGETS)
  foreach(_t IN LISTS _targets)
    get_target_property(_dirs ${_t} INTERFACE_INCLUDE_DIRECTORIES)
    if(_dirs)
      set(_kept "")
      foreach(_d IN LISTS _dirs)
        if(_d MATCHES "^\\$<" OR EXISTS "${_d}")
          list(APPEND _kept "${_d}")
        endif()
      endforeach()
      set_target_properties(${_t} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_kept}")
    endif()
  endforeach()
endfunction()
# (called once more at the end: rosidl_generate_interfaces finds more packages)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Observation.msg"
  "msg/Action.msg"
  "msg/ActionDistribution.msg"
  "msg/PolicyEvaluation.msg"
  "msg/SystemDiversity.msg"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
snd_msgs_filter_missing_includes()
