"""A neural BRDF field evaluated inside Mitsuba at the rendered surface points (``si.p``).

The alternative that ``benchmarks/field_backends.py`` measures against the texel path that
mitexture ships (``mitexture.texture.hashgrid``); kept here, with its measurements, because
it was not chosen (see benchmarks/README.md). Path (B) of the neural-texture option: instead of baking the field into bitmaps at every
texel, three Python texture plugins (``base_color``, ``roughness``, ``metallic`` of one
``principled`` BSDF) evaluate one shared :class:`NeuralBRDFField` at the shading points, so
the cost scales with pixels x spp, not with texels.

The field (the same architecture as the texel path; Dr.Jit's own hash function):

* ``x = (p - bbox_center) / extent + 0.5`` with ``extent = 1.02 * max bbox side`` (isotropic,
  ``x`` in [0, 1]^3 on the mesh);
* ``drjit.nn.HashGridEncoding(Float, 3, n_levels=16, n_features_per_level=2,
  hashmap_size=2**19, base_resolution=16, per_level_scale=1.447)`` -> 32 features;
* MLP 32 -> 64 (ReLU) -> 5 (``drjit.nn`` Linear/ReLU/Linear, packed for cooperative-vector
  evaluation: the hand-written gather-based MLP is ~300x slower in the backward pass on the
  LLVM backend, because every weight read becomes a contended scatter-add);
* ``albedo = sigmoid(o[0:3])``, ``roughness = 0.05 + 0.95 sigmoid(o[3])``,
  ``metallic = sigmoid(o[4])``.

Usage::

    import mitexture.render as R
    mi = R.init("llvm_ad_rgb")
    from mitexture.render.field_texture import NeuralBRDFField, build_field_scene, render_field

    field = NeuralBRDFField(mesh.bbox)            # hash table + MLP weights, grads enabled
    scene = build_field_scene(mi, mesh, envmap, field)
    img = render_field(mi, scene, field, camera, spp=4, seed=0)   # differentiable (Dr.Jit)
    dr.backward(dr.mean(dr.square(img - ref), axis=None))
    dr.grad(field.table), dr.grad(field.weights)

From torch (zero-copy on CPU through ``dr.wrap``), see :func:`make_torch_render_fn`.

Identical field evaluations at the same ``si.p`` are shared through a one-entry cache keyed
on the Dr.Jit variable indices of ``si.p`` (it holds ``si.p``, so the indices cannot be
recycled while cached), evaluated under ``si.is_valid()``: the principled BSDF reads its
three textures 5-7 times per call under different nested masks. Dr.Jit's value numbering
alone does *not* merge them (measured: 3 field slots without the cache cost ~3x one slot).
Separate BSDF calls (``sample`` and ``eval_pdf``) are separate symbolic calls with their own
argument variables, so the field still runs twice per path vertex (once per call).

Keep one scene per process while timing: a symbolic BSDF call traces every registered BSDF
instance, so a second live scene (e.g. a bitmap ``Renderer``) puts its BSDF into this
scene's kernels and vice versa (compile time grows, runtime a little).
"""

from __future__ import annotations

import numpy as np

from mitexture.assets import MeshData

# the field definition (see module docstring)
ENCODING = dict(
    n_levels=16,
    n_features_per_level=2,
    hashmap_size=2**19,
    base_resolution=16,
    per_level_scale=1.447,
)
HIDDEN = 64
N_OUT = 5
EXTENT_MARGIN = 1.02


def field_normalization(bbox) -> tuple[np.ndarray, float]:
    """(center (3,), extent) of the isotropic bbox normalisation x = (p - c) / extent + 0.5."""
    lo, hi = (np.asarray(b, np.float64) for b in bbox)
    center = (lo + hi) / 2
    extent = float((hi - lo).max()) * EXTENT_MARGIN
    return center, (extent if extent > 0 else 1.0)


def _encoding_class(reduce_mode):
    """``drjit.nn.HashGridEncoding``, with the table reads' ReduceMode (the mode of the
    scatter-add their reverse-mode derivative becomes) chosen explicitly. Same values: only
    ``_acc_features`` is restated with a ``mode=`` argument. ``None`` = stock class."""
    import drjit as dr
    from drjit import nn

    if reduce_mode is None:
        return nn.HashGridEncoding
    mode = (
        reduce_mode
        if isinstance(reduce_mode, dr.ReduceMode)
        else getattr(dr.ReduceMode, str(reduce_mode).capitalize())
    )

    class HashGridEncodingRM(nn.HashGridEncoding):
        def _acc_features(self, level_i, weight, index, values, active):
            nf = self.n_features_per_level
            v = dr.gather(
                self.StorageFloatXf,
                self.data,
                index,
                active,
                shape=(nf, dr.width(index)),
                mode=mode,
            )
            for k in range(nf):
                j = level_i * nf + k
                values[j] = dr.fma(v[k], self.StorageFloat(weight), values[j])

    return HashGridEncodingRM


class NeuralBRDFField:
    """Hash-grid encoding + MLP over the mesh's bounding box, as Dr.Jit arrays.

    Parameters (both flat Dr.Jit ``Float`` arrays with gradients enabled):

    * ``table``: the hash table, ``drjit.nn.HashGridEncoding.data``
      (12,599,908 floats for the fixed definition);
    * ``weights``: the MLP's packed coefficient buffer (``drjit.nn.pack`` 'training' layout,
      2,437 floats = 32*64 + 64 + 64*5 + 5 with padding rules of the packer).

    Set them with :meth:`set_params` (keeps shapes/types, re-enables gradients); the scene
    does not need rebuilding and no kernel recompiles.
    """

    def __init__(
        self,
        bbox,
        *,
        seed: int = 0,
        init_scale: float = 1e-4,
        cache: bool = True,
        reduce_mode: str | None = "expand",
    ):
        import drjit as dr
        import mitsuba as mi
        from drjit import nn

        self.mi, self.dr, self.nn = mi, dr, nn
        self.Float = mi.Float
        self.center, self.extent = field_normalization(bbox)
        self.reduce_mode = reduce_mode
        self.encoding = _encoding_class(reduce_mode)(
            mi.Float,
            3,
            **ENCODING,
            init_scale=init_scale,
            rng=dr.rng(seed=seed),
        )
        net = nn.Sequential(nn.Linear(-1, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, N_OUT))
        net = net.alloc(mi.TensorXf, self.encoding.n_output_features, rng=dr.rng(seed=seed + 1))
        self.net = nn.pack(net, layout="training")
        self.cache_enabled = cache
        self._cache_key = None
        self._cache_val = None
        self.n_evaluations = 0  # traced field evaluations (not cache hits), for tests
        self.enable_grad()

    # -- parameters ---------------------------------------------------------------------------
    @property
    def table(self):
        return self.encoding.data

    @property
    def weights(self):
        return self.net["weights"]

    def params(self) -> dict:
        """{'table': ..., 'weights': ...}: pass as ``params`` to ``mi.render`` / optimisers."""
        return {"table": self.table, "weights": self.weights}

    def scene_parameters(self):
        """The parameters as a ``mi.SceneParameters`` (what ``mi.render`` requires to route
        gradients; they are not part of ``mi.traverse(scene)``: the three textures share
        them and they are set through :meth:`set_params`)."""
        mi = self.mi
        flags = +mi.ParamFlags.Differentiable
        return mi.SceneParameters(
            {
                "field.table": (self.table, None, None, flags),
                "field.weights": (self.weights, None, None, flags),
            }
        )

    def enable_grad(self) -> None:
        self.dr.enable_grad(self.encoding.data, self.net["weights"])

    def set_params(self, table=None, weights=None, *, grad: bool = True) -> None:
        """Replace the hash table and/or the packed MLP weights (any array castable to Float).

        The arrays are used as given (not copied), so AD edges into them are kept: this is how
        :func:`make_torch_render_fn` routes gradients to torch tensors. ``grad=False`` leaves
        their gradient state alone.
        """
        dr, Float = self.dr, self.Float

        def as_float(x):
            if isinstance(x, Float):
                return x
            if dr.is_tensor_v(x):  # e.g. what dr.wrap makes of a torch tensor: keep AD
                return x.array if isinstance(x.array, Float) else Float(x.array)
            return Float(np.ascontiguousarray(np.asarray(x, np.float32).reshape(-1)))

        if table is not None:
            table = as_float(table)
            if dr.width(table) != dr.width(self.encoding.data):
                raise ValueError(
                    f"table has {dr.width(table)} entries, expected {dr.width(self.encoding.data)}"
                )
            self.encoding.data = table
        if weights is not None:
            weights = as_float(weights)
            if dr.width(weights) != dr.width(self.weights):
                raise ValueError(
                    f"weights has {dr.width(weights)} entries, expected {dr.width(self.weights)}"
                )
            self._rebind_weights(weights)
        if grad:
            self.enable_grad()
        self.clear_cache()

    def _rebind_weights(self, buf) -> None:
        """Point the packed buffer and every layer's matrix views at ``buf`` (an in-place
        copy, what ``net['weights'] = buf`` does, would cut the AD edge to ``buf``)."""
        nn = self.nn
        for layer in self.net.layers:
            if isinstance(layer, nn.Linear):
                for view in (layer.weights, layer.bias):
                    if view is not None:
                        view.buffer = buf
        self.net._packed_buffer = buf

    def state_numpy(self) -> dict[str, np.ndarray]:
        return {"table": np.array(self.table), "weights": np.array(self.weights)}

    # -- evaluation ---------------------------------------------------------------------------
    def normalize(self, p) -> list:
        c, e = self.center, self.extent
        return [(p[i] - float(c[i])) * (1.0 / e) + 0.5 for i in range(3)]

    def raw(self, x, active=True) -> list:
        """The 5 MLP outputs at normalised points ``x`` (list of 3 Floats in [0, 1])."""
        feats = self.encoding(x, active)
        return list(self.net(self.nn.CoopVec(list(feats))))

    def eval_points(self, p, active=True, *, sanitize: bool = False) -> dict:
        """{'albedo': (3 Floats), 'roughness': Float, 'metallic': Float} at world points ``p``.

        ``sanitize`` maps non-finite coordinates to 0.5 and clamps to [0, 1] (a no-op on the
        mesh, which lies in [0.01, 0.99]^3).
        """
        dr = self.dr
        x = self.normalize(p)
        if sanitize:
            x = [dr.select(dr.isfinite(v), dr.clip(v, 0.0, 1.0), 0.5) for v in x]
        o = self.raw(x, active)
        s = [dr.rcp(1.0 + dr.exp(-v)) for v in o]
        return {
            "albedo": (s[0], s[1], s[2]),
            "roughness": dr.fma(s[3], 0.95, 0.05),
            "metallic": s[4],
        }

    def eval_si(self, si, active) -> dict:
        """The field at a surface interaction, shared between the three textures.

        The principled BSDF reads its textures several times per call under different
        (nested) masks; all reads at the same ``si.p`` share one evaluation masked by
        ``si.is_valid()`` (a superset of every mask a BSDF is called with). Its inputs are
        sanitised, so lanes outside the caller's mask compute finite values whose adjoint is
        zero. With ``cache=False`` every read evaluates the field under its own mask.
        """
        p = si.p
        if not self.cache_enabled:
            self.n_evaluations += 1
            return self.eval_points(p, active)
        key = (p.x.index, p.y.index, p.z.index)
        if self._cache_key is not None and self._cache_key[0] == key:
            return self._cache_val
        self.n_evaluations += 1
        val = self.eval_points(p, si.is_valid(), sanitize=True)
        # hold p so its variable indices stay reserved while the entry exists
        self._cache_key = (key, p)
        self._cache_val = val
        return val

    def clear_cache(self) -> None:
        self._cache_key = None
        self._cache_val = None


def _texture_class(mi):
    class FieldTexture(mi.Texture):
        """One channel group ('albedo' | 'roughness' | 'metallic') of a NeuralBRDFField."""

        def __init__(self, props=None, field: NeuralBRDFField | None = None, channel="albedo"):
            super().__init__(props if props is not None else mi.Properties())
            self.field = field
            self.channel = channel

        def _value(self, si, active):
            return self.field.eval_si(si, active)[self.channel]

        def eval(self, si, active=True):
            v = self._value(si, active)
            if self.channel == "albedo":
                return mi.Color3f(*v)
            return mi.Color3f(v, v, v)

        def eval_3(self, si, active=True):
            return self.eval(si, active)

        def eval_1(self, si, active=True):
            v = self._value(si, active)
            if self.channel == "albedo":
                return mi.luminance(mi.Color3f(*v))
            return v

        def mean(self):
            return 0.5

        def max(self):
            return 1.0

        def is_spatially_varying(self):
            return True

        def to_string(self):
            return f"FieldTexture[channel={self.channel}]"

    return FieldTexture


_CLASSES: dict = {}


def field_texture(mi, field: NeuralBRDFField, channel: str):
    """A Mitsuba texture object reading ``channel`` of ``field`` (for a load_dict slot)."""
    cls = _CLASSES.get(mi.variant())
    if cls is None:
        cls = _CLASSES[mi.variant()] = _texture_class(mi)
    return cls(mi.Properties(), field, channel)


def build_field_scene(
    mi,
    mesh: MeshData,
    envmap: np.ndarray,
    field: NeuralBRDFField,
    *,
    slots: tuple[str, ...] = ("albedo", "roughness", "metallic"),
    constants: dict | None = None,
    envmap_scale: float = 1.0,
    envmap_rotation_deg: float = 0.0,
    max_depth: int = 2,
    width: int = 256,
    height: int = 256,
    fov_x_deg: float = 40.0,
    rfilter: str = "box",
):
    """The scene of :func:`mitexture.render.scene.build_scene`, with field textures.

    ``slots`` chooses which principled parameters read the field (the others get
    ``constants[name]`` or 0.5), used to measure the cost of 1 vs 3 field slots.
    """
    from mitexture.material import BSDF_PARAM
    from mitexture.render.scene import build_scene

    constants = {"albedo": 0.5, "roughness": 0.5, "metallic": 0.0, **(constants or {})}
    bsdf_props = {"type": "principled"}
    for k in ("albedo", "roughness", "metallic"):
        if k in slots:
            bsdf_props[BSDF_PARAM[k]] = field_texture(mi, field, k)
        else:
            v = float(constants[k])
            bsdf_props[BSDF_PARAM[k]] = {"type": "rgb", "value": [v, v, v]} if k == "albedo" else v
    return build_scene(
        mi,
        mesh,
        None,
        envmap,
        bsdf=mi.load_dict(bsdf_props),
        envmap_scale=envmap_scale,
        envmap_rotation_deg=envmap_rotation_deg,
        max_depth=max_depth,
        width=width,
        height=height,
        fov_x_deg=fov_x_deg,
        rfilter=rfilter,
    )


def set_camera(mi, scene, camera) -> None:
    """Point the scene's sensor at a :class:`mitexture.render.camera.Camera`."""
    p = mi.traverse(scene)
    p["sensor.to_world"] = mi.AffineTransform4f(np.asarray(camera.to_world, np.float64))
    p["sensor.x_fov"] = float(camera.fov_x_deg)
    size = p["sensor.film.size"]
    if (int(size[0]), int(size[1])) != (camera.width, camera.height):
        p["sensor.film.size"] = mi.ScalarVector2u(int(camera.width), int(camera.height))
    p.update()


def render_field(mi, scene, field: NeuralBRDFField, camera=None, *, spp=4, seed=0):
    """Differentiable render (Dr.Jit TensorXf, (H, W, 4)) w.r.t. ``field.params()``."""
    if camera is not None:
        set_camera(mi, scene, camera)
    field.clear_cache()
    seed = int(seed) % 2**31
    img = mi.render(
        scene,
        field.scene_parameters(),
        spp=int(spp),
        seed=seed,
        seed_grad=(seed + 0x9E3779B9) % 2**31,
    )
    field.clear_cache()
    return img


def make_torch_render_fn(mi, scene, field: NeuralBRDFField):
    """``fn(table, weights, spp, seed) -> (H, W, 4)`` torch tensor, differentiable w.r.t. the
    torch tensors ``table`` (12,599,908 floats) and ``weights`` (packed, 2,437 floats).

    The torch tensors must be float32, contiguous and 1-D (dr.wrap then shares memory).
    """
    import drjit as dr

    @dr.wrap(source="torch", target="drjit")
    def fn(table, weights, spp, seed):
        field.set_params(table, weights, grad=False)  # dr.wrap already enabled their grads
        return render_field(mi, scene, field, spp=spp, seed=seed)

    return fn
