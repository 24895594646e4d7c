<scene version="3.0.0">
  <integrator type="prb">
    <integer name="max_depth" value="2" />
    <boolean name="hide_emitters" value="true" />
  </integrator>
  <sensor type="perspective" id="camera">
    <float name="fov" value="40.0" />
    <string name="fov_axis" value="x" />
    <transform name="to_world">
      <matrix value="-0.7071067811865476 0.1830127018922193 0.6830127018922192 -2.382155963217937 0.0 0.9659258262890682 -0.25881904510252074 1.0111189441293822 -0.7071067811865475 -0.18301270189221933 -0.6830127018922193 2.5722014632179375 0.0 0.0 0.0 1.0" />
    </transform>
    <sampler type="independent">
      <integer name="sample_count" value="64" />
    </sampler>
    <film type="hdrfilm">
      <integer name="width" value="256" />
      <integer name="height" value="256" />
      <string name="pixel_format" value="rgba" />
      <rfilter type="box" />
    </film>
  </sensor>
  <emitter type="envmap" id="envmap">
    <string name="filename" value="envmaps/mud_road_puresky.hdr" />
    <float name="scale" value="1.0" />
    <transform name="to_world">
      <rotate y="1" angle="0.0" />
    </transform>
  </emitter>
  <shape type="obj" id="mesh">
    <string name="filename" value="meshes/spot/spot.obj" />
    <boolean name="flip_tex_coords" value="true" />
    <bsdf type="twosided" id="bsdf">
      <bsdf type="principled">
        <texture name="base_color" type="bitmap">
          <string name="filename" value="meshes/spot/spot_texture.png" />
          <string name="wrap_mode" value="clamp" />
        </texture>
        <float name="roughness" value="0.5" />
        <float name="metallic" value="0.0" />
      </bsdf>
    </bsdf>
  </shape>
</scene>
