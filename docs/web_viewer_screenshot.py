"""The README's Rerun screenshot (docs/rerun-web-viewer.png): a headless Chromium opens the URL that
`selfcal view RUN.mcap --serve` prints and takes a picture once the run has loaded.

Needs Playwright (`pip install playwright`) and a Chromium of the system's (Debian: `apt-get
install chromium`); no GPU: Chromium renders WebGL in software (SwiftShader).

    selfcal view runs/<id>/run.mcap --serve --web-port 9090 &
    python docs/web_viewer_screenshot.py 'http://127.0.0.1:9090/?url=rerun+http://127.0.0.1:9876/proxy' out.png
"""

import argparse
import time

from playwright.sync_api import sync_playwright


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("url", help="the web viewer's URL, as `selfcal view --serve` prints it")
    p.add_argument("out", help="the PNG to write")
    p.add_argument("--wait", type=float, default=40.0, help="s to let the viewer load and draw (default 40)")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    args = p.parse_args()
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=args.chromium, headless=True, args=[
            "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"])
        page = browser.new_page(viewport={"width": 1600, "height": 900})
        # WebGL: Chromium's software WebGPU draws a canvas that its screenshots leave blank
        page.goto(args.url + ("&" if "?" in args.url else "?") + "renderer=webgl")
        time.sleep(args.wait)
        page.screenshot(path=args.out)
        browser.close()


if __name__ == "__main__":
    main()
