<scene version="3.0.0">
  <integrator type="prb">
    <integer name="max_depth" value="2" />
    <boolean name="hide_emitters" value="true" />
  </integrator>
  <sensor type="perspective" id="camera">
    <float name="fov" value="40.0" />
    <string name="fov_axis" value="x" />
    <transform name="to_world">
      <matrix value="-0.7071067811865477 0.18301270189221924 0.6830127018922192 -4.2040001688242326 0.0 0.9659258262890683 -0.2588190451025207 2.7185342725277266 -0.7071067811865475 -0.1830127018922193 -0.6830127018922194 4.271244668824234 0.0 0.0 0.0 1.0" />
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
    <string name="filename" value="envmaps/st_fagans_interior.hdr" />
    <float name="scale" value="1.0" />
    <transform name="to_world">
      <rotate y="1" angle="0.0" />
    </transform>
  </emitter>
  <shape type="obj" id="mesh">
    <string name="filename" value="meshes/pitcher/pitcher.obj" />
    <boolean name="flip_tex_coords" value="true" />
    <bsdf type="twosided" id="bsdf">
      <bsdf type="principled">
        <rgb name="base_color" value="0.8 0.55 0.2" />
        <float name="roughness" value="0.3" />
        <float name="metallic" value="1.0" />
      </bsdf>
    </bsdf>
  </shape>
</scene>
