# Runs inside the QEMU guest (busybox sh) after vivid is loaded as /dev/video0.
# Each probe call prints one RESULT line; a hang is cut off by `timeout`.
V=/dev/video0
p() { t=$1; shift; timeout "$t" probe "$@" || echo "PROBE_RC=$? $*"; }
p 60 refuse $V
p 60 doctor $V
p 60 yuyv $V 640 480 5
p 60 yuyv $V 1280 720 3
p 90 yuyv $V 1920 1080 3
p 60 golden $V /tmp/golden.rgb && echo "GOLDEN $(sha256sum /tmp/golden.rgb | cut -d' ' -f1)"
p 60 record $V /tmp/rec
p 60 controls $V
p 90 drops $V
p 90 disconnect $V
if [ -e /lib/modules/v4l2loopback.ko ]; then
  # v4l2loopback 0.12.7 refuses a new producer format after a session: fresh module per size.
  for s in "640 480 3" "640 480 3 corrupt" "2592 1944 1"; do
    set -- $s
    insmod /lib/modules/v4l2loopback.ko video_nr=10 exclusive_caps=1 max_buffers=4 card_label=FakeOV5640 || echo "INSMOD_FAIL v4l2loopback"
    p 180 mjpeg /dev/video10 $1 $2 $3 /jpg/${1}x${2}.jpg $4
    rmmod v4l2loopback || echo "RMMOD_FAIL v4l2loopback"
  done
fi
true
