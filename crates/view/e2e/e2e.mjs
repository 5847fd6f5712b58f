// End-to-end test of `voxcast view` in real headless Chromium.
//
// usage: node e2e.mjs VOXCAST_BINARY DATASET_DIR SCREENSHOT.png [MULTICHANNEL_DATASET_DIR [LABEL_OVERLAY_DIR]]
//
// Starts the viewer on a free port, opens the printed URL, drags (orbit), checks the image
// changed and refined to a final PNG frame, edits the transfer function on its canvas, checks
// the image changed again, and saves a screenshot. Prints the frame rate while dragging and the
// time to refine. With a multichannel dataset it then opens that one too and checks the channel
// list: hiding a channel and recolouring one change the image. With a label dataset on the first
// dataset's grid it opens the first with `--overlay` and checks the overlay's row: named, marked as
// labels, and hiding it changes the image. Ends with the line "N passed, N failed".
import { spawn } from "node:child_process";
import { existsSync } from "node:fs";
import { chromium } from "playwright-core";

const [binary, dataset, screenshot, multichannel, overlay] = process.argv.slice(2);
if (!binary || !dataset || !screenshot) {
  console.error("usage: node e2e.mjs VOXCAST_BINARY DATASET_DIR SCREENSHOT.png");
  process.exit(2);
}
const browserPath = ["/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome"].find(existsSync);
if (!browserPath) {
  console.error("no chromium found (apt-get install -y chromium)");
  process.exit(2);
}

let passed = 0;
let failed = 0;
function check(name, ok, detail = "") {
  if (ok) passed++;
  else failed++;
  console.log(`${ok ? "ok  " : "FAIL"} ${name}${detail ? ` (${detail})` : ""}`);
}

// Start the viewer on `dir` and read its URL.
function startViewer(dir, extra = []) {
  const server = spawn(binary, ["view", dir, "--no-browser", ...extra], { stdio: ["ignore", "pipe", "inherit"] });
  const url = new Promise((resolve, reject) => {
    let out = "";
    const timer = setTimeout(() => reject(new Error(`no URL from voxcast view: ${out}`)), 60000);
    server.stdout.on("data", (d) => {
      out += d;
      const m = out.match(/http:\/\/\S+\?token=[0-9a-f]+/);
      if (m) {
        clearTimeout(timer);
        resolve(m[0]);
      }
    });
    server.on("exit", (code) => reject(new Error(`voxcast view exited with ${code}: ${out}`)));
  });
  return { server, url };
}
const first = startViewer(dataset);
const server = first.server;
const url = await first.url;
check("voxcast view prints a URL with a token of at least 128 bits", /token=[0-9a-f]{32,}/.test(url), url.replace(/token=.*/, "token=..."));

const browser = await chromium.launch({ executablePath: browserPath, args: ["--no-sandbox"] });
try {
  const page = await browser.newPage({ viewport: { width: 1280, height: 800 } });
  const errors = [];
  page.on("pageerror", (e) => errors.push(String(e)));
  page.on("console", (m) => m.type() === "error" && errors.push(m.text()));

  // Without the token: 401.
  const bare = await page.goto(url.replace(/\?token=.*/, ""));
  check("the page without the token is refused", bare.status() === 401, `status ${bare.status()}`);

  await page.goto(url);
  errors.length = 0; // the refused load above logs its 401s
  check("the token is dropped from the address bar", !page.url().includes("token="), page.url());
  const frames = () => page.evaluate(() => window.voxcast.frames);
  // Wait until the final frame of the newest request sent is on screen.
  const waitFinalOn = (page) =>
    page.waitForFunction(
      () => {
        const v = window.voxcast;
        return v.lastMeta?.final && v.lastMeta.seq === v.lastSeqSent && !v.pendingInteractive;
      },
      null,
      { timeout: 60000 },
    );
  const waitFinal = () => waitFinalOn(page);
  // A digest of the canvas pixels (sum and a rolling hash over a sparse grid).
  const digestOn = (page) =>
    page.evaluate(() => {
      const c = document.getElementById("image");
      const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
      let h = 0;
      let lit = 0;
      for (let i = 0; i < d.length; i += 4 * 7) {
        h = (h * 31 + d[i] + 7 * d[i + 1] + 13 * d[i + 2]) >>> 0;
        if (d[i] + d[i + 1] + d[i + 2] > 30) lit++;
      }
      return { h, lit };
    });
  const digest = () => digestOn(page);

  await waitFinal();
  const first = await digest();
  check("the first final frame shows the volume", first.lit > 100, `${first.lit} lit samples`);

  // Drag for about 1.5 s, like a user orbiting.
  const box = await page.locator("#viewport").boundingBox();
  const cx = box.x + box.width / 2;
  const cy = box.y + box.height / 2;
  const framesBefore = await frames();
  await page.mouse.move(cx, cy);
  await page.mouse.down();
  const t0 = Date.now();
  for (let i = 1; i <= 60; i++) {
    await page.mouse.move(cx + i * 4, cy + Math.sin(i / 8) * 40);
    await page.waitForTimeout(25);
  }
  const dragSeconds = (Date.now() - t0) / 1000;
  const dragFrames = (await frames()) - framesBefore;
  const fps = dragFrames / dragSeconds;
  await page.mouse.up();
  const tUp = Date.now();
  await page.waitForTimeout(200); // the page sends its still request once the drag ends
  await waitFinal();
  const refine = (Date.now() - tUp) / 1000;
  const afterDrag = await digest();
  check("frames stream while dragging", dragFrames >= 5, `${dragFrames} frames in ${dragSeconds.toFixed(2)} s = ${fps.toFixed(1)} fps`);
  check("the view refines to a final PNG frame within seconds of the drag", refine < 10, `${refine.toFixed(2)} s after mouse up`);
  check("dragging changed the image", afterDrag.h !== first.h);
  const dragMeta = await page.evaluate(() => window.voxcast.lastMeta);
  console.log(`final frame: ${dragMeta.width}x${dragMeta.height} ${dragMeta.format}, render ${dragMeta.render_ms.toFixed(0)} ms`);

  // Edit the transfer function: add a strongly opaque point on the opacity curve.
  const tf = await page.locator("#tf").boundingBox();
  await page.mouse.dblclick(tf.x + tf.width * 0.3, tf.y + tf.height * 0.1);
  const points = await page.evaluate(() => window.voxcast.tf.sigma.length);
  await page.waitForTimeout(200);
  await waitFinal();
  const afterTf = await digest();
  check("the transfer-function edit added a point", points >= 2, `${points} opacity points`);
  check("editing the transfer function changed the image", afterTf.h !== afterDrag.h);

  // Wheel zoom.
  await page.mouse.move(cx, cy);
  await page.mouse.wheel(0, -400);
  await page.waitForTimeout(300);
  await waitFinal();
  const zoomed = await page.evaluate(() => window.voxcast.view.distance);
  check("the wheel zooms in", zoomed < 2.2, `distance ${zoomed.toFixed(2)}`);

  // Issue #9: switch to MIP with a clip plane; the image changes, the server accepts the request.
  const beforeMode = await digest();
  await page.selectOption("#mode", "mip");
  await page.fill("#planes", "0,0,1,0");
  await page.locator("#planes").dispatchEvent("change");
  await page.waitForTimeout(200);
  await waitFinal();
  const afterMode = await digest();
  check("MIP with a clip plane changed the image", afterMode.h !== beforeMode.h);
  await page.selectOption("#mode", "dvr");
  await page.fill("#planes", "");
  await page.locator("#planes").dispatchEvent("change");
  await page.waitForTimeout(200);
  await waitFinal();

  const stats = await page.locator("#stats").textContent();
  check("a stats line reports time, levels, bricks and bytes", /render \d+ ms/.test(stats) && /levels/.test(stats) && /bricks/.test(stats) && /MiB/.test(stats), stats);
  check("no errors in the page", errors.length === 0, errors.join("; "));
  await page.screenshot({ path: screenshot });
  console.log(`screenshot: ${screenshot}`);
  console.log(`measured: drag ${fps.toFixed(1)} fps, refine ${refine.toFixed(2)} s`);

  // Issue 21: a multichannel dataset's channel list drives the frame.
  if (multichannel) {
    const mc = startViewer(multichannel);
    try {
      const mpage = await browser.newPage({ viewport: { width: 1280, height: 800 } });
      const merrors = [];
      mpage.on("pageerror", (e) => merrors.push(String(e)));
      mpage.on("console", (m) => m.type() === "error" && merrors.push(m.text()));
      await mpage.goto(await mc.url);
      await waitFinalOn(mpage);
      const rows = await mpage.locator("#channels .channel").count();
      check("the channel list shows every channel", rows === 2, `${rows} rows`);
      const both = await digestOn(mpage);
      check("both channels are drawn", both.lit > 100, `${both.lit} lit samples`);
      await mpage.locator('#channels .channel[data-channel="1"] input.visible').uncheck();
      await mpage.waitForTimeout(200);
      await waitFinalOn(mpage);
      const one = await digestOn(mpage);
      check("hiding a channel changes the image", one.h !== both.h);
      const sent = await mpage.evaluate(() => window.voxcast.channels.map((c) => c.visible));
      check("the hidden channel is sent as hidden", sent[0] === true && sent[1] === false, JSON.stringify(sent));
      const color = mpage.locator('#channels .channel[data-channel="0"] input.color');
      await color.evaluate((el) => {
        el.value = "#ff4000";
        el.dispatchEvent(new Event("input"));
        el.dispatchEvent(new Event("change"));
      });
      await mpage.waitForTimeout(200);
      await waitFinalOn(mpage);
      const recoloured = await digestOn(mpage);
      check("recolouring a channel changes the image", recoloured.h !== one.h);
      await mpage.locator('#channels .channel[data-channel="1"] input.edit').check();
      const active = await mpage.evaluate(() => window.voxcast.active);
      check("the editor switches to the chosen channel", active === 1, `active ${active}`);
      check("no errors in the multichannel page", merrors.length === 0, merrors.join("; "));
      const shot = screenshot.replace(/\.png$/, "") + "-channels.png";
      await mpage.screenshot({ path: shot });
      console.log(`screenshot: ${shot}`);
      await mpage.close();
    } finally {
      mc.server.kill("SIGINT");
    }
  }

  // Issue 21 item 2: a label overlay is one more row, and it draws.
  if (overlay) {
    const ov = startViewer(dataset, ["--overlay", overlay]);
    try {
      const opage = await browser.newPage({ viewport: { width: 1280, height: 800 } });
      const oerrors = [];
      opage.on("pageerror", (e) => oerrors.push(String(e)));
      opage.on("console", (m) => m.type() === "error" && oerrors.push(m.text()));
      await opage.goto(await ov.url);
      await waitFinalOn(opage);
      const rows = await opage.locator("#channels .channel").count();
      check("an overlay adds a row to the channel list", rows === 2, `${rows} rows`);
      const row = opage.locator('#channels .channel[data-channel="1"]');
      const text = await row.textContent();
      const colors = await row.locator("input.color").count();
      check("the overlay's row is named and marked as labels, with nothing to edit", /labels/.test(text) && colors === 0, text);
      const shown = await digestOn(opage);
      await row.locator("input.visible").uncheck();
      await opage.waitForTimeout(200);
      await waitFinalOn(opage);
      const hidden = await digestOn(opage);
      check("hiding the label overlay changes the image", hidden.h !== shown.h);
      check("no errors in the overlay page", oerrors.length === 0, oerrors.join("; "));
      await opage.close();
    } finally {
      ov.server.kill("SIGINT");
    }
  }
} catch (e) {
  check("the end-to-end run completed", false, String(e));
} finally {
  await browser.close();
  server.kill("SIGINT");
}
console.log(`${passed} passed, ${failed} failed`);
process.exit(failed === 0 ? 0 : 1);
