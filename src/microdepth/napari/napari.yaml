name: microdepth
display_name: microdepth
contributions:
  commands:
    - id: microdepth.get_reader
      python_name: microdepth.napari._reader:get_reader
      title: Open an OTMR folder or a microdepth prediction CSV
    - id: microdepth.depth_widget
      python_name: microdepth.napari._widget:DepthWidget
      title: Depth of every frame
  readers:
    - command: microdepth.get_reader
      accepts_directories: true
      filename_patterns: ["*.csv"]
  widgets:
    - command: microdepth.depth_widget
      display_name: Depth of every frame
