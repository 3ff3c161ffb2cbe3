/* KidMesh report: the interactive 3-D view of each stage. No library, no request.
   Each <script type="application/json" id="view3d-data-STAGE"> block holds a surface (base64
   float32 positions in mm about its centre, uint32 triangles, uint8 RGB per vertex and colouring);
   it is drawn on <canvas id="view3d-STAGE"> with WebGL, or on a 2-D canvas where WebGL is missing.
   Drag to turn, wheel to zoom, double-click to reset; the buttons with data-view3d-field switch
   every view to that colouring. The first view is anterior (the patient's right on the left),
   superior up, as the still images. canvas.dataset.renderer says which drawing was used. */
(function () {
  "use strict";

  function decode(text, Type) {
    var binary = atob(text), bytes = new Uint8Array(binary.length);
    for (var i = 0; i < binary.length; i++) { bytes[i] = binary.charCodeAt(i); }
    return new Type(bytes.buffer);
  }

  function vertexNormals(pos, tri) {
    var n = new Float32Array(pos.length), t, k, c, i;
    for (t = 0; t < tri.length; t += 3) {
      var a = 3 * tri[t], b = 3 * tri[t + 1], d = 3 * tri[t + 2];
      var ux = pos[b] - pos[a], uy = pos[b + 1] - pos[a + 1], uz = pos[b + 2] - pos[a + 2];
      var vx = pos[d] - pos[a], vy = pos[d + 1] - pos[a + 1], vz = pos[d + 2] - pos[a + 2];
      var nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
      for (k = 0; k < 3; k++) {
        c = 3 * tri[t + k];
        n[c] += nx; n[c + 1] += ny; n[c + 2] += nz;
      }
    }
    for (i = 0; i < n.length; i += 3) {
      var l = Math.sqrt(n[i] * n[i] + n[i + 1] * n[i + 1] + n[i + 2] * n[i + 2]) || 1;
      n[i] /= l; n[i + 1] /= l; n[i + 2] /= l;
    }
    return n;
  }

  /* Rows: the screen's right, up and towards-the-viewer axes in world RAS, after turning the
     anterior view by yaw (about the screen's vertical) and pitch (about its horizontal). */
  function screenAxes(yaw, pitch) {
    var cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
    var base = [[-1, 0, 0], [0, 0, 1], [0, 1, 0]];
    var turn = [[cy, 0, sy], [sp * sy, cp, -sp * cy], [-cp * sy, sp, cp * cy]];
    var out = [[0, 0, 0], [0, 0, 0], [0, 0, 0]], r, c, k;
    for (r = 0; r < 3; r++) {
      for (c = 0; c < 3; c++) {
        for (k = 0; k < 3; k++) { out[r][c] += turn[r][k] * base[k][c]; }
      }
    }
    return out;
  }

  var VERTEX = "attribute vec3 position; attribute vec3 normal; attribute vec3 colour;" +
    "uniform mat3 rotation; uniform vec3 scale; varying vec3 shaded;" +
    "void main() { vec3 s = rotation * position; vec3 n = rotation * normal;" +
    " shaded = colour * (0.35 + 0.65 * abs(n.z));" +
    " gl_Position = vec4(s.x * scale.x, s.y * scale.y, -s.z * scale.z, 1.0); }";
  var FRAGMENT = "precision mediump float; varying vec3 shaded;" +
    "void main() { gl_FragColor = vec4(shaded, 1.0); }";

  function compile(gl, type, source) {
    var shader = gl.createShader(type);
    gl.shaderSource(shader, source);
    gl.compileShader(shader);
    if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) { throw new Error(gl.getShaderInfoLog(shader)); }
    return shader;
  }

  function buffer(gl, target, data) {
    var b = gl.createBuffer();
    gl.bindBuffer(target, b);
    gl.bufferData(target, data, gl.STATIC_DRAW);
    return b;
  }

  function webglDrawer(canvas, mesh) {
    var gl = canvas.getContext("webgl", {preserveDrawingBuffer: true, antialias: true});
    if (!gl) { return null; }
    var wide = mesh.vertices > 65535;
    if (wide && !gl.getExtension("OES_element_index_uint")) { return null; }
    var program = gl.createProgram();
    gl.attachShader(program, compile(gl, gl.VERTEX_SHADER, VERTEX));
    gl.attachShader(program, compile(gl, gl.FRAGMENT_SHADER, FRAGMENT));
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS)) { throw new Error(gl.getProgramInfoLog(program)); }
    gl.useProgram(program);
    function attribute(name, data, size, type, normalised) {
      var location = gl.getAttribLocation(program, name);
      var b = buffer(gl, gl.ARRAY_BUFFER, data);
      gl.enableVertexAttribArray(location);
      gl.vertexAttribPointer(location, size, type, normalised, 0, 0);
      return {buffer: b, location: location};
    }
    attribute("position", mesh.positions, 3, gl.FLOAT, false);
    attribute("normal", mesh.normals, 3, gl.FLOAT, false);
    var colours = {}, field;
    for (field in mesh.colours) {
      if (Object.prototype.hasOwnProperty.call(mesh.colours, field)) {
        colours[field] = buffer(gl, gl.ARRAY_BUFFER, mesh.colours[field]);
      }
    }
    var colourLocation = gl.getAttribLocation(program, "colour");
    gl.enableVertexAttribArray(colourLocation);
    buffer(gl, gl.ELEMENT_ARRAY_BUFFER, wide ? mesh.triangles : new Uint16Array(mesh.triangles));
    var rotation = gl.getUniformLocation(program, "rotation"), scale = gl.getUniformLocation(program, "scale");
    gl.enable(gl.DEPTH_TEST);
    return function draw(axes, zoom, field) {
      gl.viewport(0, 0, canvas.width, canvas.height);
      gl.clearColor(1, 1, 1, 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.bindBuffer(gl.ARRAY_BUFFER, colours[field]);
      gl.vertexAttribPointer(colourLocation, 3, gl.UNSIGNED_BYTE, true, 0, 0);
      // GLSL takes column-major matrices: the transpose of the rows
      gl.uniformMatrix3fv(rotation, false, [axes[0][0], axes[1][0], axes[2][0], axes[0][1], axes[1][1],
                                            axes[2][1], axes[0][2], axes[1][2], axes[2][2]]);
      var s = zoom / mesh.scale, aspect = canvas.height / canvas.width;
      gl.uniform3f(scale, s * aspect, s, 0.5 / mesh.scale);
      gl.drawElements(gl.TRIANGLES, mesh.triangles.length, wide ? gl.UNSIGNED_INT : gl.UNSIGNED_SHORT, 0);
    };
  }

  function canvasDrawer(canvas, mesh) {
    var ctx = canvas.getContext("2d"), n = mesh.triangles.length / 3;
    var X = new Float32Array(mesh.vertices), Y = new Float32Array(mesh.vertices), Z = new Float32Array(mesh.vertices);
    var order = new Uint32Array(n), depth = new Float32Array(n);
    return function draw(axes, zoom, field) {
      var p = mesh.positions, tri = mesh.triangles, rgb = mesh.colours[field], i, t, k;
      var s = zoom * 0.5 * canvas.height / mesh.scale, cx = canvas.width / 2, cy = canvas.height / 2;
      for (i = 0; i < mesh.vertices; i++) {
        var x = p[3 * i], y = p[3 * i + 1], z = p[3 * i + 2];
        X[i] = axes[0][0] * x + axes[0][1] * y + axes[0][2] * z;
        Y[i] = axes[1][0] * x + axes[1][1] * y + axes[1][2] * z;
        Z[i] = axes[2][0] * x + axes[2][1] * y + axes[2][2] * z;
      }
      for (t = 0; t < n; t++) {
        order[t] = t;
        depth[t] = Z[tri[3 * t]] + Z[tri[3 * t + 1]] + Z[tri[3 * t + 2]];
      }
      order.sort(function (a, b) { return depth[a] - depth[b]; });   // far to near: the painter's order
      ctx.fillStyle = "#fff";
      ctx.fillRect(0, 0, canvas.width, canvas.height);
      for (i = 0; i < n; i++) {
        t = order[i];
        var a = tri[3 * t], b = tri[3 * t + 1], c = tri[3 * t + 2];
        var ux = X[b] - X[a], uy = Y[b] - Y[a], uz = Z[b] - Z[a], vx = X[c] - X[a], vy = Y[c] - Y[a], vz = Z[c] - Z[a];
        var nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
        var shade = 0.35 + 0.65 * Math.abs(nz) / (Math.sqrt(nx * nx + ny * ny + nz * nz) || 1);
        var colour = [0, 0, 0];
        for (k = 0; k < 3; k++) { colour[k] = Math.round(shade * (rgb[3 * a + k] + rgb[3 * b + k] + rgb[3 * c + k]) / 3); }
        ctx.fillStyle = "rgb(" + colour.join(",") + ")";
        ctx.beginPath();
        ctx.moveTo(cx + s * X[a], cy - s * Y[a]);
        ctx.lineTo(cx + s * X[b], cy - s * Y[b]);
        ctx.lineTo(cx + s * X[c], cy - s * Y[c]);
        ctx.closePath();
        ctx.fill();
        ctx.strokeStyle = ctx.fillStyle;     // closes the hairline seams between neighbours
        ctx.lineWidth = 0.6;
        ctx.stroke();
      }
    };
  }

  function View(canvas, record) {
    var mesh = {positions: decode(record.positions, Float32Array), triangles: decode(record.triangles, Uint32Array),
                vertices: record.vertices, scale: record.scale_mm, colours: {}};
    for (var key in record.colours) {
      if (Object.prototype.hasOwnProperty.call(record.colours, key)) {
        mesh.colours[key] = decode(record.colours[key], Uint8Array);
      }
    }
    mesh.normals = vertexNormals(mesh.positions, mesh.triangles);
    var draw = webglDrawer(canvas, mesh), self = this, pending = false, drag = null;
    canvas.dataset.renderer = draw ? "webgl" : "2d";
    if (!draw) { draw = canvasDrawer(canvas, mesh); }
    this.yaw = 0; this.pitch = 0; this.zoom = 0.9; this.field = "wss"; this.frames = 0;
    this.redraw = function () {
      if (pending) { return; }
      pending = true;
      window.requestAnimationFrame(function () {
        pending = false;
        draw(screenAxes(self.yaw, self.pitch), self.zoom, self.field);
        self.frames += 1;
        canvas.dataset.frames = String(self.frames);
      });
    };
    canvas.addEventListener("pointerdown", function (e) {
      drag = {x: e.clientX, y: e.clientY};
      canvas.setPointerCapture(e.pointerId);
    });
    canvas.addEventListener("pointermove", function (e) {
      if (!drag) { return; }
      self.yaw += 0.01 * (e.clientX - drag.x);
      self.pitch += 0.01 * (e.clientY - drag.y);
      drag = {x: e.clientX, y: e.clientY};
      self.redraw();
    });
    canvas.addEventListener("pointerup", function () { drag = null; });
    canvas.addEventListener("wheel", function (e) {
      e.preventDefault();
      self.zoom = Math.min(20, Math.max(0.2, self.zoom * Math.exp(-0.0015 * e.deltaY)));
      self.redraw();
    }, {passive: false});
    canvas.addEventListener("dblclick", function () {
      self.yaw = 0; self.pitch = 0; self.zoom = 0.9;
      self.redraw();
    });
    this.redraw();
  }

  var views = [];
  Array.prototype.forEach.call(document.querySelectorAll("canvas.view3d"), function (canvas) {
    var data = document.getElementById("view3d-data-" + canvas.dataset.stage);
    if (data) { views.push(new View(canvas, JSON.parse(data.textContent))); }
  });
  Array.prototype.forEach.call(document.querySelectorAll("[data-view3d-field]"), function (button) {
    button.setAttribute("aria-pressed", String(button.dataset.view3dField === "wss"));
    button.addEventListener("click", function () {
      var field = button.dataset.view3dField;
      Array.prototype.forEach.call(document.querySelectorAll("[data-view3d-field]"), function (other) {
        other.setAttribute("aria-pressed", String(other === button));
      });
      views.forEach(function (view) { view.field = field; view.redraw(); });
    });
  });
}());
