// The camera view both the replay and the teleop pages draw: the ideal circle (image centre,
// ra_i) in green, the actual one (the UGVs' centre, ra_a) in orange, and the UGVs if known.

export function drawCamera(canvas, camera, ugvs = []) {
  const context = canvas.getContext("2d");
  const [cx, cy, ugvX, ugvY, raI, raA] = camera;
  const scale = canvas.width / (2 * cx);
  context.fillStyle = "#1b2a1b";
  context.fillRect(0, 0, canvas.width, canvas.height);
  context.lineWidth = 2;
  context.strokeStyle = "#8fd18f";
  context.beginPath();
  context.arc(cx * scale, cy * scale, raI * scale, 0, 2 * Math.PI);
  context.stroke();
  context.fillStyle = "#e8e8e8";
  for (const [x, y] of ugvs) context.fillRect(x * scale - 4, y * scale - 4, 8, 8);
  context.strokeStyle = "#ffb347";
  context.beginPath();
  context.arc(ugvX * scale, ugvY * scale, raA * scale, 0, 2 * Math.PI);
  context.stroke();
  context.fillStyle = "#ffb347";
  context.fillRect(ugvX * scale - 2, ugvY * scale - 2, 4, 4);
}
